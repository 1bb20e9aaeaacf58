"""The run folder: its data contract (``contract``), its crash-safe writers (``writer``: manifest,
journal, m(t) files, summary) and the readers of its data (``reader``: manifest, m(t) finished or in progress,
summary; ``journal``: the journal's events; ``integrity``: the checksums).

The store owns the format; the runner writes through ``RunStore`` and the analysis reads
through ``read_mt`` and ``read_summary``, so a column is named in one place.
"""

import importlib

#: name → the module of the store that defines it, imported on first use: the protocol's
#: checks need the contract's column names, not pandas (the reader) nor the writers
_WHERE = {
    **dict.fromkeys(
        (
            "DATA_DIR_NAME",
            "JOURNAL_NAME",
            "MANIFEST_NAME",
            "MT_COLUMNS",
            "MT_CSV_METADATA_PREFIX",
            "MT_METADATA_KEY",
            "MT_SCHEMA",
            "REQUIRED_SUMMARY_COLUMNS",
            "SUMMARY_BOOL_COLUMNS",
            "SUMMARY_COLUMNS",
            "SUMMARY_CSV_NAME",
            "SUMMARY_PARQUET_NAME",
            "SUMMARY_UTC_COLUMNS",
            "mt_path",
            "repeat_stem",
        ),
        "contract",
    ),
    "read_journal": "journal",
    **dict.fromkeys(("read_manifest", "read_mt", "read_mt_metadata", "read_mt_partial", "read_summary"), "reader"),
    **dict.fromkeys(("RepeatWriter", "RunStore", "utc_now"), "writer"),
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(f"labflux.store.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'labflux.store' has no attribute {name!r}")
