"""The run folder: its data contract (``contract``), its crash-safe writers (``writer``: manifest,
journal, m(t) files, summary) and the readers of its data (``reader``: manifest, journal, m(t) finished or in progress,
summary).

The store owns the format; the runner writes through ``RunStore`` and the analysis reads
through ``read_mt`` and ``read_summary``, so a column is named in one place.
"""

from labflux.store.contract import (
    DATA_DIR_NAME,
    JOURNAL_NAME,
    MANIFEST_NAME,
    MT_COLUMNS,
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    MT_SCHEMA,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_BOOL_COLUMNS,
    SUMMARY_COLUMNS,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
    SUMMARY_UTC_COLUMNS,
    mt_path,
    repeat_stem,
)
from labflux.store.reader import read_journal, read_manifest, read_mt, read_mt_metadata, read_mt_partial, read_summary
from labflux.store.writer import RepeatWriter, RunStore, utc_now

__all__ = [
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
    "RepeatWriter",
    "RunStore",
    "mt_path",
    "read_journal",
    "read_manifest",
    "read_mt",
    "read_mt_metadata",
    "read_mt_partial",
    "read_summary",
    "repeat_stem",
    "utc_now",
]
