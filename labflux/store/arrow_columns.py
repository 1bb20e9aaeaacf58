"""Arrow columns built from their buffers, so that writing a run never imports pandas.

``pyarrow.array`` (and ``record_batch``, ``Table.from_pylist``, everything built on it) asks
whether its argument is a pandas object, and to ask it imports pandas: 0.3–0.4 s of CPU that
``labflux run`` would spend on every command although nothing it writes is a DataFrame.
``pyarrow.Array.from_buffers`` asks nothing. ``numeric_column`` wraps a numpy array;
``column`` builds a column of Python values with the type ``pyarrow.array`` would infer for
them (null, bool, int64, double, string) and hands anything else to ``pyarrow.array`` itself,
so the files are the same either way (``tests/test_store.py`` compares the two).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

_NUMPY_TYPES = {np.dtype(np.float64): pa.float64(), np.dtype(np.int64): pa.int64(), np.dtype(bool): pa.bool_()}


def _bitmap(flags: np.ndarray | list[bool]) -> pa.Buffer:
    """Arrow's bit-packed booleans (least significant bit first)."""
    return pa.py_buffer(np.packbits(np.asarray(flags, dtype=bool), bitorder="little"))


def numeric_column(values: np.ndarray) -> pa.Array:
    """A float64, int64 or bool numpy array as an Arrow array without nulls (NaN stays a value,
    as ``pyarrow.array`` keeps it)."""
    values = np.ascontiguousarray(values)
    arrow_type = _NUMPY_TYPES.get(values.dtype)
    if arrow_type is None or values.ndim != 1:
        raise TypeError(f"numeric_column: a 1-d float64, int64 or bool array, not {values.dtype} {values.shape}")
    data = _bitmap(values) if values.dtype == bool else pa.py_buffer(values)
    return pa.Array.from_buffers(arrow_type, len(values), [None, data], null_count=0)


def _kind(value) -> str | None:
    """The inferred-type family of one Python value; None for a value this module leaves to pyarrow."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int" if -(2**63) <= value < 2**63 else None
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "str"
    return None


def column(values: list) -> pa.Array:
    """A list of Python values (None for missing) as the Arrow array ``pyarrow.array(values)``
    gives: all None → null, bools → bool, ints → int64, ints and floats → double, str → string."""
    kinds = {_kind(v) for v in values}
    kinds.discard("null")
    n = len(values)
    if None in kinds or (len(kinds) > 1 and kinds != {"int", "float"}):
        return pa.array(values)  # a type this module does not build, or a mix pyarrow decides (or refuses)
    if not kinds:
        return pa.nulls(n)
    valid = np.fromiter((v is not None for v in values), dtype=bool, count=n)
    null_count = int(n - valid.sum())
    validity = _bitmap(valid) if null_count else None
    kind = kinds.pop() if len(kinds) == 1 else "float"
    if kind == "str":
        encoded = [b"" if v is None else v.encode("utf-8") for v in values]
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum([len(b) for b in encoded], out=offsets[1:])
        if offsets[-1] >= 2**31:
            return pa.array(values)  # a large_string's worth: pyarrow's own choice
        return pa.Array.from_buffers(
            pa.string(),
            n,
            [validity, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(encoded))],
            null_count=null_count,
        )
    if kind == "bool":
        data = _bitmap([bool(v) for v in values])
        return pa.Array.from_buffers(pa.bool_(), n, [validity, data], null_count=null_count)
    dtype, arrow_type = (np.int64, pa.int64()) if kind == "int" else (np.float64, pa.float64())
    filled = np.array([0 if v is None else v for v in values], dtype=dtype)
    return pa.Array.from_buffers(arrow_type, n, [validity, pa.py_buffer(filled)], null_count=null_count)


def table_from_rows(rows: list[dict], columns: tuple[str, ...]) -> pa.Table:
    """The table ``pyarrow.Table.from_pylist`` makes of ``rows`` restricted to ``columns``
    (a key a row lacks is a null)."""
    return pa.Table.from_arrays([column([row.get(c) for row in rows]) for c in columns], names=list(columns))
