"""The simulated rig's results are the same to the bit after a change made for speed.

A small protocol (the unvibrated Φ0, a point where the bed leaves the floor for part of each
cycle, one at Γ = 4; two repeats of 20 s) runs on the simulated rig; a digest of what it wrote
is compared with the one the code before the fig3 campaign's speed-up wrote (commit c9974ac):
every m(t) CSV's rows (the text of each float is its shortest round trip, so the same text is
the same double), the m(t) Parquet columns' bytes, summary.parquet's columns (less the times
of day) and each repeat's journal record (less its time of day and the files' digests, which
name the run). A change that moves any reading, fit or state by one bit fails here.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pyarrow.parquet as pq

from conftest import run_on_the_sim_rig

PROTOCOL = """
name = "reference"
seed = 7
acquisition_s = 20
repeats = 2

[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91

[[sweep]]
kind = "unvibrated"

[[sweep]]
kind = "frequency_gamma"
gammas = [1.5, 4.0]
frequencies_hz = [30.0]
"""

#: what the code of commit c9974ac wrote for PROTOCOL (``_digest``)
REFERENCE_SHA256 = "f9731ebda95e14c84e68e41e2604d0e5e1030686dcc50e6735d14383112fe01d"

#: a record's keys that say when or where it was written, not what was measured
_VOLATILE = {"utc", "prev", "sha256", "bytes", "file", "start_utc"}


def _digest(run_dir: Path) -> str:
    h = hashlib.sha256()
    for path in sorted((run_dir / "data").iterdir()):
        if path.suffix == ".csv":
            h.update(path.name.encode())
            h.update(path.read_bytes().split(b"\n", 1)[1])  # the rows (the first line: the metadata)
        elif path.suffix == ".parquet":
            table = pq.read_table(path)
            for name in table.column_names:
                h.update(name.encode())
                h.update(table[name].to_numpy().tobytes())
    summary = pq.read_table(run_dir / "summary.parquet")
    for name in summary.column_names:
        if "utc" not in name:
            h.update(name.encode())
            h.update(json.dumps(summary[name].to_pylist()).encode())
    for line in (run_dir / "journal.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["event"] == "step_done":
            h.update(json.dumps({k: v for k, v in record.items() if k not in _VOLATILE}, sort_keys=True).encode())
    return h.hexdigest()


def test_the_simulated_rig_writes_the_same_results_to_the_bit_as_before_the_speed_up(tmp_path):
    assert _digest(run_on_the_sim_rig(PROTOCOL, tmp_path, "reference.toml")) == REFERENCE_SHA256
