"""Reading a run's journal back (``journal.jsonl``): its events, in order, their hash chain
checked (``labflux.store.chain``).

Its own module because both the readers (``labflux.store.reader``) and the checksums
(``labflux.store.integrity``, whose digests are journal records) need it, and the readers check
files through the checksums: here it sits below both. Light: no pandas, no pyarrow.
"""

from __future__ import annotations

import json
import pathlib

from labflux.errors import DataError, UserError
from labflux.store.chain import ANCHOR_KEY, ChainCheck, check_anchor, check_chain
from labflux.store.contract import JOURNAL_NAME, MANIFEST_NAME


def read_journal(path) -> list[dict]:
    """The events of a journal (``journal.jsonl``, or the run folder holding it), in order.

    A missing journal has no events; a last line without its newline (torn by a crash, or
    being written now) is left out, and so is a line of an old journal (before the chain) that
    is not a JSON object. A broken chain (a record edited, deleted, inserted or moved), or a
    journal that does not hold the head its manifest recorded (cut short), is a ``DataError``
    in one line naming what was found: its records are not read as the run's.
    """
    path = _journal_path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise UserError(f"{path}: unreadable journal ({exc.strerror or exc})") from None
    chain = check_journal(path, raw)
    if chain.problems:
        more = f" (and {len(chain.problems) - 1} more)" if len(chain.problems) > 1 else ""
        raise DataError(
            f"{path}: broken hash chain: {chain.problems[0]}{more}; refused "
            f"(labflux verify {path.parent} lists the damage)"
        )
    return chain.records


def check_journal(path, raw: bytes | None = None) -> ChainCheck:
    """The chain of a journal (``check_chain``), and its head against the one its run folder's
    manifest recorded (a problem when the journal was cut short or its head replaced)."""
    path = _journal_path(path)
    # the manifest first: read after the journal, a manifest just written could count lines
    # the journal read before it did not hold yet
    recorded = manifest_anchor(path.parent)
    if raw is None:
        raw = path.read_bytes()
    chain = check_chain(raw)
    why = check_anchor(chain, recorded, MANIFEST_NAME)
    if why:
        chain.problems.append(why)
    return chain


def manifest_anchor(run_dir) -> dict | None:
    """The journal's head as the manifest recorded it when it was last written (None: no
    manifest, not readable, or written before the chain). The manifest's own checksum is
    the readers' business (``labflux.store.reader.read_manifest``)."""
    try:
        manifest = json.loads((pathlib.Path(run_dir) / MANIFEST_NAME).read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    return manifest.get(ANCHOR_KEY) if isinstance(manifest, dict) else None


def _journal_path(path) -> pathlib.Path:
    path = pathlib.Path(path)
    return path / JOURNAL_NAME if path.is_dir() else path
