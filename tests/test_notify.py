"""Notifications: the rig file's [notify] channels (apprise) tell people the next operator step N
minutes of rig time before it, a wait, a flag and the end; a channel that fails changes nothing."""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from conftest import run_labflux

pytest.importorskip("apprise", reason="the notifications' channels are the 'notify' extra (apprise)")
pytestmark = pytest.mark.timeout(120)


class _Receiver(BaseHTTPRequestHandler):
    got: list[dict]

    def do_POST(self):  # noqa: N802 - http.server's name
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.server.got.append(json.loads(body))  # type: ignore[attr-defined]
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args):  # quiet
        pass


@pytest.fixture
def receiver():
    """A local HTTP endpoint that keeps what it is sent (apprise's json:// posts JSON)."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    server.got = []  # type: ignore[attr-defined]
    server.timeout = 5
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def _rig(tmp_path: Path, urls: list[str], step_due_min: float = 5) -> Path:
    rig = tmp_path / "rig.toml"
    rig.write_text(
        f"[notify]\nurls = {json.dumps(urls)}\nstep_due_min = {step_due_min}\npage_url = \"http://bench-pc:8765\"\n"
    )
    return rig


def _journal(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]


def test_the_next_operator_step_is_told_n_minutes_of_rig_time_before_it(tmp_path, receiver):
    url = f"json://127.0.0.1:{receiver.server_address[1]}/hook"
    res = run_labflux("run", "quickstart", "--rig", _rig(tmp_path, [url]), "--out", tmp_path / "runs", "--quiet")
    assert res.returncode == 0, res.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    events = _journal(run_dir)
    notices = [e for e in events if e["event"] == "notified" and e["kind"] == "step_due"]
    step_rig_s = {e["step"]: e["rig_state"]["t_s"] for e in events if e["event"] == "step_done" and "rig_state" in e}
    operator_steps = [e["step"] for e in events if e["event"] == "step_done" and e["kind"] == "refill"]
    assert sorted(n["step"] for n in notices) == operator_steps  # every refill told ahead, once
    visits = sorted(step_rig_s[e["step"]] for e in events if e["event"] == "step_done" and e["kind"] != "acquire")
    for n in notices:
        at_s = step_rig_s[n["step"]]
        since_last_visit_s = at_s - max(t for t in visits if t < at_s)
        expected_s = min(300.0, since_last_visit_s)  # 5 min ahead, or at the visit before when that is nearer
        lead_s = at_s - n["rig_t_s"]
        # a 10 s chunk of readings and the plan's settle estimates (3 s a new set-point) are the play
        assert expected_s - 25 <= lead_s <= expected_s + 5, (n, lead_s, expected_s)
    assert any(at_s - n["rig_t_s"] > 280 for n in notices)
    got = receiver.got
    due = [m for m in got if "operator step due" in m["title"]]
    assert len(due) == len(notices)
    assert all(run_dir.name in m["title"] for m in got)
    assert all(f"http://bench-pc:8765/runs/{run_dir.name}" in m["message"] for m in due)
    assert "Refill the vessel" in due[0]["message"]
    (end,) = [m for m in got if "complete" in m["title"]]
    assert "4 points" in end["message"] and "no repeat flagged" in end["message"]


def test_step_due_min_zero_tells_no_step_ahead(tmp_path, receiver):
    url = f"json://127.0.0.1:{receiver.server_address[1]}/hook"
    rig = _rig(tmp_path, [url], step_due_min=0)
    res = run_labflux("run", "quickstart", "--rig", rig, "--out", tmp_path / "runs", "--quiet", "--repeats", "1")
    assert res.returncode == 0, res.stderr
    assert [m for m in receiver.got if "operator step due" in m["title"]] == []
    assert [m for m in receiver.got if "complete" in m["title"]]


def test_a_channel_that_fails_is_logged_and_changes_nothing(tmp_path):
    dead = "json://127.0.0.1:9/nobody-listens"  # the discard port: nothing answers there
    args = ("run", "quickstart", "--repeats", "2", "--acquisition-s", "30", "--quiet")
    res = run_labflux(*args, "--rig", _rig(tmp_path, [dead]), "--out", tmp_path / "told")
    assert res.returncode == 0, res.stderr
    res = run_labflux(*args, "--out", tmp_path / "untold")
    assert res.returncode == 0, res.stderr
    (told,), (untold,) = (tmp_path / "told").iterdir(), (tmp_path / "untold").iterdir()
    import pandas as pd

    def data(run_dir):
        df = pd.read_csv(run_dir / "summary.csv")
        return df.drop(columns=[c for c in df.columns if "utc" in c])

    assert len(data(told)) == 4
    pd.testing.assert_frame_equal(data(told), data(untold))
    assert "not delivered" in (told / "run.log").read_text()


def test_a_url_apprise_does_not_know_is_one_line_and_exit_2(tmp_path):
    res = run_labflux("run", "quickstart", "--rig", _rig(tmp_path, ["nonsense://x"]), "--out", tmp_path / "runs")
    assert res.returncode == 2 and "Traceback" not in res.stderr and "nonsense://x" in res.stderr
    assert not (tmp_path / "runs").exists()


def test_a_campaigns_end_is_told(tmp_path, receiver):
    url = f"json://127.0.0.1:{receiver.server_address[1]}/hook"
    _rig(tmp_path, [url], step_due_min=0)
    campaign = tmp_path / "c.toml"
    campaign.write_text('name = "told"\nrig = "rig.toml"\n[[run]]\nprotocol = "quickstart"\nrepeats = 1\n')
    res = run_labflux("campaign", "run", campaign, "--out", tmp_path / "out", "--quiet")
    assert res.returncode == 0, res.stderr
    titles = [m["title"] for m in receiver.got]
    assert any("campaign told complete" in t for t in titles) and any("the run complete" in t for t in titles)
