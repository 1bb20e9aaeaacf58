"""Reading a run's journal back (``journal.jsonl``): its events, in order.

Its own module because both the readers (``labflux.store.reader``) and the checksums
(``labflux.store.integrity``, whose digests are journal records) need it, and the readers check
files through the checksums: here it sits below both. Light: no pandas, no pyarrow.
"""

from __future__ import annotations

import json
import pathlib

from labflux.errors import UserError
from labflux.store.contract import JOURNAL_NAME


def read_journal(path) -> list[dict]:
    """The events of a journal (``journal.jsonl``, or the run folder holding it), in order.

    A missing journal has no events; a line that is not a JSON object (torn by a crash, or
    being written now) is skipped.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / JOURNAL_NAME
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise UserError(f"{path}: unreadable journal ({exc})") from None
    events = []
    for line in text.splitlines():
        try:
            event = json.loads(line)
        except (ValueError, RecursionError):  # torn, or nested past what a journal line holds
            continue
        if isinstance(event, dict):
            events.append(event)
    return events
