"""The journal's hash chain (schema 3): the journal is the run's root of trust.

Every record the store writes ends with two fields::

    {"event": "step_done", ..., "seq": 17, "prev": "<SHA-256 of line 17's bytes>"}

``seq`` is the record's place in the journal (0 for its first line) and ``prev`` the SHA-256
(hex) of the previous line's bytes without its newline; the first line's ``prev`` is
``GENESIS``. A record edited, deleted, inserted or moved breaks a link, and ``check_chain``
names the line. The *head* (the hash of the last line and the number of lines) is written
into the manifest (``ANCHOR_KEY``) and the summary's Parquet metadata whenever they are
written, so a journal cut short at its tail is found too (``check_anchor``).

Journals of schema 1 and 2 (written before the chain) have no ``prev``: they are read as
before and said to be "not chained (written before v3)". A schema 2 journal resumed by this
code is chained from its first new line on, which links to the last old one.

Only whole lines count: a last line without its newline is torn (a crash while it was written,
or being written now) and left out of the chain (``labflux.store.writer`` sets it aside on resume).
Light: no pandas, no pyarrow.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

#: ``prev`` of a journal's first record
GENESIS = "0" * 64
#: the manifest's key for the journal's head when the manifest was written
ANCHOR_KEY = "journal_chain"
#: what a line that is no JSON object is (``labflux verify`` lists those lines together)
NOT_A_RECORD = "is not a JSON record (damaged)"
#: the first journal schema with the chain (``labflux.store.records.SCHEMA_VERSION``)
CHAINED_SCHEMA = 3


def line_hash(line: bytes) -> str:
    """A journal line's link: the SHA-256 (hex) of its bytes, without its newline."""
    return hashlib.sha256(line).hexdigest()


@dataclass
class ChainCheck:
    """What ``check_chain`` found in a journal's bytes."""

    records: list[dict] = field(default_factory=list)  #: the lines that are JSON objects, in order
    n_lines: int = 0  #: whole lines (each ends with a newline; blank ones included)
    n_unchained: int = 0  #: lines before the first chained one (written before v3)
    head_sha256: str = GENESIS  #: the link of the last whole line (GENESIS: none)
    problems: list[str] = field(default_factory=list)  #: each names a line: what breaks the chain
    unreadable: list[int] = field(default_factory=list)  #: line numbers (1-based) that are no JSON object
    torn: bytes = b""  #: the last line's bytes when it has no newline (torn)
    line_hashes: list[str] = field(default_factory=list)  #: each whole line's link, in order

    @property
    def chained(self) -> bool:
        return self.n_unchained < self.n_lines

    @property
    def intact(self) -> bool:
        return not self.problems

    def note(self) -> str | None:
        """What a reader says of a journal (partly) written before the chain; None: all chained."""
        if not self.n_lines or self.n_unchained == 0:
            return None
        if not self.chained:
            return "not chained (written before v3): an edited or deleted record cannot be found"
        return (
            f"lines 1-{self.n_unchained} not chained (written before v3); chained from line {self.n_unchained + 1} on"
        )


def split_lines(raw: bytes) -> tuple[list[bytes], bytes]:
    """A journal's whole lines (without their newlines) and its torn last line (b"": none)."""
    if not raw:
        return [], b""
    parts = raw.split(b"\n")
    return parts[:-1], parts[-1]


def check_chain(raw: bytes) -> ChainCheck:
    """Check the links of a journal's bytes; every problem names a line (1-based)."""
    lines, torn = split_lines(raw)
    out = ChainCheck(n_lines=len(lines), torn=torn)
    hashes = [line_hash(line) for line in lines]
    out.line_hashes = hashes
    where = {h: n for n, h in enumerate(hashes, 1)}
    last_seq: int | None = None
    for n, line in enumerate(lines, 1):
        record = _record(line)
        if record is None:
            if line.strip():
                out.unreadable.append(n)
            if out.n_unchained == n - 1:
                out.n_unchained = n  # a damaged line of an old journal: verify says it, readers skip it
            else:
                out.problems.append(f"line {n} {NOT_A_RECORD}")
                last_seq = last_seq + 1 if last_seq is not None else n - 1
            continue
        out.records.append(record)
        prev, seq = record.get("prev"), record.get("seq")
        if prev is None:
            if out.n_unchained == n - 1:
                out.n_unchained = n
            else:
                out.problems.append(f"line {n} has no link to the record before it (inserted, or its link removed)")
            continue
        expected = hashes[n - 2] if n > 1 else GENESIS
        seq_ok = isinstance(seq, int) and seq == (n - 1 if last_seq is None else last_seq + 1)
        if prev != expected:
            found = where.get(prev) if isinstance(prev, str) else None
            if prev == GENESIS and n > 1:
                out.problems.append(f"line {n} claims to be the journal's first record (records before it inserted)")
            elif found is not None:
                out.problems.append(
                    f"line {n} is out of place: it follows line {found} in the chain (records reordered)"
                )
            elif isinstance(seq, int) and last_seq is not None and seq > last_seq + 1:
                gone = f"record {last_seq + 1}" if seq == last_seq + 2 else f"records {last_seq + 1}-{seq - 1}"
                out.problems.append(f"{gone} deleted before line {n}")
            elif isinstance(seq, int) and last_seq is None and n == 1 and seq > 0:
                out.problems.append(f"the journal's first {seq} record(s) deleted")
            elif n == 1:
                out.problems.append(
                    "line 1 edited: its link does not start a journal (records before it deleted, or it was edited)"
                )
            else:
                out.problems.append(f"line {n - 1} edited (line {n} links to another record)")
        elif not seq_ok:
            out.problems.append(f"line {n}: its number (seq {seq!r}) edited")
        last_seq = seq if isinstance(seq, int) else (last_seq + 1 if last_seq is not None else n - 1)
    out.head_sha256 = hashes[-1] if hashes else GENESIS
    return out


def _record(line: bytes) -> dict | None:
    try:
        record = json.loads(line.decode("utf-8", errors="replace"))  # a stray byte: the rest still reads
    except (ValueError, RecursionError):
        return None
    return record if isinstance(record, dict) else None


def anchor(n_lines: int, head_sha256: str) -> dict:
    """What the manifest and the summary keep of the journal's head when they are written."""
    return {"schema": CHAINED_SCHEMA, "records": n_lines, "head_sha256": head_sha256}


def check_anchor(chain: ChainCheck, recorded, where: str) -> str | None:
    """What is wrong with the journal against a head ``where`` (the manifest, the summary)
    recorded; None when the journal holds that head (or nothing was recorded)."""
    if not isinstance(recorded, dict):
        return None
    n, head = recorded.get("records"), recorded.get("head_sha256")
    if not isinstance(n, int) or not isinstance(head, str) or n < 0:
        return f"{where}'s record of the journal's head is damaged"
    if n == 0:
        return None
    if chain.n_lines < n:
        return (
            f"cut short: it holds {chain.n_lines} whole line(s) where {where} counted {n} "
            f"when it was written (its tail deleted)"
        )
    if chain.line_hashes[n - 1] != head:
        return f"line {n} is not the record {where} recorded as the journal's head (edited or replaced)"
    return None
