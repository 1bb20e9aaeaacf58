"""Editing a run's journal by hand, as a person (or a tool) could: the cases the hash chain
(``labflux.store.chain``) must find, and a journal made as one written before the chain."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

#: the manifest's key for the journal's head (``labflux.store.chain.ANCHOR_KEY``; by value, so
#: these helpers load with code of before the chain, to show a test fails there)
ANCHOR_KEY = "journal_chain"


def journal_lines(run: Path) -> list[bytes]:
    return (run / "journal.jsonl").read_bytes().splitlines()


def write_lines(run: Path, lines: list[bytes]) -> None:
    (run / "journal.jsonl").write_bytes(b"".join(line + b"\n" for line in lines))


def index_of(run: Path, predicate) -> int:
    """The 0-based index of the first journal line whose record satisfies ``predicate``."""
    for k, line in enumerate(journal_lines(run)):
        if predicate(json.loads(line)):
            return k
    raise AssertionError("no such journal record")


def edit_record(run: Path, k: int, **changes) -> None:
    lines = journal_lines(run)
    record = json.loads(lines[k])
    record.update(changes)
    lines[k] = json.dumps(record).encode()
    write_lines(run, lines)


def delete_record(run: Path, k: int) -> None:
    lines = journal_lines(run)
    del lines[k]
    write_lines(run, lines)


def swap_records(run: Path, k: int) -> None:
    lines = journal_lines(run)
    lines[k], lines[k + 1] = lines[k + 1], lines[k]
    write_lines(run, lines)


def as_before_the_chain(run: Path) -> None:
    """The run folder as labflux wrote it before the journal's chain (schema 2): no ``seq`` and
    ``prev`` in its records, no head in its manifest nor in its summary. (The files' checksums
    are not recorded again: use it with the checksums forgotten, or on the journal alone.)"""
    lines = []
    for line in journal_lines(run):
        try:
            record = json.loads(line)
        except ValueError:
            lines.append(line)
            continue
        record.pop("seq", None)
        record.pop("prev", None)
        lines.append(json.dumps(record).encode())
    write_lines(run, lines)
    manifest = run / "manifest.json"
    if manifest.is_file():
        data = json.loads(manifest.read_text())
        data.pop(ANCHOR_KEY, None)
        manifest.write_text(json.dumps(data, indent=2, sort_keys=True))
    summary = run / "summary.parquet"
    if summary.is_file():
        pq.write_table(pq.read_table(summary).replace_schema_metadata(None), summary)


def write_chained(run: Path, records: list[dict], tail: bytes = b"") -> None:
    """The journal holding ``records``, chained as the store chains them (``seq``, ``prev``), and
    ``tail`` after them (a torn line); the manifest's head made to match: a run folder made by
    hand that is whole (a run stopped part-way, built from a finished one)."""
    from labflux.store.chain import GENESIS, anchor, line_hash

    head, lines = GENESIS, []
    for n, record in enumerate(records):
        body = {k: v for k, v in record.items() if k not in ("seq", "prev")}
        line = json.dumps({**body, "seq": n, "prev": head}).encode()
        lines.append(line)
        head = line_hash(line)
    (run / "journal.jsonl").write_bytes(b"".join(line + b"\n" for line in lines) + tail)
    manifest = run / "manifest.json"
    if manifest.is_file():
        data = json.loads(manifest.read_text())
        data[ANCHOR_KEY] = anchor(len(lines), head)
        manifest.write_text(json.dumps(data, indent=2, sort_keys=True))


#: run locks the tests hold for folders they made as if a run were writing them (released at exit)
_HELD: list = []


def hold_run_lock(run: Path) -> None:
    """Hold the run folder's lock in this process, as the process running it would."""
    from labflux.store.run_lock import RunLock

    _HELD.append(RunLock(run).acquire())
