"""The people of a campaign in a real browser (headless Chromium, as ``test_web_browser``): an
observer is not offered the stop and is refused it (403); an operator stops a running simulated
run from its page, as ``labflux stop`` does (shaker off), and the run's journal names them; an
admin starts a queued protocol from the list page and it runs to the end.

The waits count the run's progress (its process, its journal), never wall seconds.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
pytest.importorskip("selenium.webdriver", reason="selenium (the test extra) is not installed")

from conftest import ROOT, labflux_cmd, run_labflux, sigint_default  # noqa: E402
from labflux.shipped import resolve_protocol  # noqa: E402
from labflux.store import read_journal  # noqa: E402
from serve_helpers import Server  # noqa: E402
from test_web_browser import _until, browser  # noqa: E402, F401 - the browser fixture and the waits

#: The served folder's actions log (``labflux.web.actions.ACTIONS_LOG_NAME``).
ACTIONS_LOG_NAME = ".labflux-serve-actions.jsonl"


def _add(users_file: Path, name: str, role: str) -> str:
    res = run_labflux("serve", "--add-user", name, "--role", role, "--users-file", users_file)
    assert res.returncode == 0, res.stderr
    return next(line.strip() for line in res.stdout.splitlines() if line.startswith("    "))


def _as(d, server: Server, token: str, path: str = "/") -> None:
    """Open ``path`` as the holder of ``token`` (its cookie replaces the one before)."""
    d.get(f"{server.base}{path}?token={token}")
    d.execute_script("window.confirm = () => true;")  # the person answers yes to "Stop this run?"


def _post(d, url: str) -> int:
    """A POST from the page with the page's own token in the header, as its buttons send: the status."""
    return d.execute_async_script(
        "const done = arguments[arguments.length - 1];"
        "const t = (document.querySelector('meta[name=\"labflux-operator-token\"]') || {}).content || '';"
        "fetch(arguments[0], {method: 'POST', headers: {'Content-Type': 'application/json', 'X-Labflux-Token': t},"
        " body: '{}'}).then((r) => done(r.status), (e) => done(String(e)));",
        url,
    )


def _shown(d, element_id: str) -> bool:
    found = d.find_elements("id", element_id)
    return bool(found) and found[0].is_displayed()


@pytest.mark.timeout(300)
def test_an_observer_cannot_stop_a_run_and_an_operator_can_and_the_journal_says_who(browser, tmp_path):  # noqa: F811 - the fixture
    served = tmp_path / "runs"
    served.mkdir()
    users_file = tmp_path / "users.json"
    observer, operator = _add(users_file, "olga", "observer"), _add(users_file, "ada", "operator")
    admin = _add(users_file, "root", "admin")
    server = Server(served, "--users-file", users_file)
    # a run that goes on for minutes of wall time (4 points x 60 s at the rig's pace)
    run = subprocess.Popen(
        labflux_cmd(
            "run", "quickstart", "--out", served, "--quiet", "--repeats", "1", "--acquisition-s", "60", "--speed", "1"
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        preexec_fn=sigint_default,
    )
    try:
        run_dir = _until(
            lambda: next((p for p in served.iterdir() if (p / "journal.jsonl").exists()), None), run, "the run's folder"
        )
        _until(
            lambda: any(e["event"] == "step_started" or e["event"] == "started" for e in read_journal(run_dir)),
            run,
            "the run under way",
        )
        # the observer: the page offers no stop, and the server refuses one (403)
        _as(browser, server, observer, f"/runs/{run_dir.name}")
        _until(
            lambda: browser.execute_script("return (window.labfluxPage || {}).status") == "running",
            run,
            "the observer's page showing the run running",
        )
        assert not _shown(browser, "stop")
        assert _post(browser, f"/api/runs/{run_dir.name}/stop") == 403
        assert run.poll() is None  # still running
        # the operator: offered the stop; it stops the run as labflux stop does
        _as(browser, server, operator, f"/runs/{run_dir.name}")
        button = _until(lambda: _shown(browser, "stop") and browser.find_element("id", "stop"), run, "the stop button")
        button.click()
        assert run.wait(120) != 0  # interrupted (exit 130), not complete
        action = _until(
            lambda: browser.execute_script("return (window.labfluxPage || {}).action"), None, "the page's answer"
        )
        assert action["status"] == 200 and action["body"]["state"] == "off", action
        assert action["body"]["by"] == "ada"
        assert "Stopped by ada: output off" in browser.find_element("id", "action-note").text
        events = read_journal(run_dir)
        last = events[-1]
        # the run's own record: the output off, and who asked. (A paced simulated run stopped during
        # an acquisition ends "failed: ValueError: the simulated world cannot go back in time", as
        # under labflux stop: a fault of the simulator's, reported; the record still names who asked.)
        assert last["event"] in ("interrupted", "failed") and last["shaker_state"] == "off", last
        assert re.search(r"web page: operator ada from 127\.0\.0\.1 \(process \d+\), process \d+\)", last["reason"]), (
            last["reason"]
        )
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["status"] == last["event"] and manifest["shaker_state"] == "off"
        logged = [json.loads(line) for line in (served / ACTIONS_LOG_NAME).read_text().splitlines()]
        assert [(a["who"], a["action"], a["outcome"]) for a in logged] == [("ada", "stop", "off")]
        # stopped: the stop is offered no more
        _until(
            lambda: browser.execute_script("return (window.labfluxPage || {}).status") != "running",
            None,
            "the page showing the run stopped",
        )
        assert not _shown(browser, "stop")
        assert not _shown(browser, "resume")  # an operator does not resume
        # the admin resumes it from its page, with the command its manifest records; it runs to the end
        _as(browser, server, admin, f"/runs/{run_dir.name}")
        _until(lambda: _shown(browser, "resume"), None, "the admin's resume button")
        browser.find_element("id", "resume").click()
        action = _until(
            lambda: (
                (browser.execute_script("return (window.labfluxPage || {}).action") or {}).get("what") == "resume"
                and browser.execute_script("return window.labfluxPage.action")
            ),
            None,
            "the resume's answer",
        )
        assert action["status"] == 200 and "--resume" in action["body"]["command"], action
        _until(
            lambda: json.loads((run_dir / "manifest.json").read_text()).get("status") == "complete",
            _Pid(action["body"]["pid"]),
            "the resumed run complete",
        )
        assert any(e["event"] == "resumed" for e in read_journal(run_dir))
        logged = [json.loads(line) for line in (served / ACTIONS_LOG_NAME).read_text().splitlines()]
        assert [(a["who"], a["action"]) for a in logged] == [("ada", "stop"), ("root", "resume")]
    finally:
        if run.poll() is None:
            run.terminate()
            run.wait(30)
        server.close()


@pytest.mark.timeout(300)
def test_an_admin_starts_a_queued_protocol_from_the_list_and_it_runs_to_the_end(browser, tmp_path):  # noqa: F811 - the fixture
    served = tmp_path / "runs"
    (served / "queue").mkdir(parents=True)
    text = resolve_protocol("quickstart").read_text()
    text = re.sub(r"(?m)^acquisition_s = .*$", "acquisition_s = 10", re.sub(r"(?m)^repeats = .*$", "repeats = 1", text))
    (served / "queue" / "short.toml").write_text(text)
    users_file = tmp_path / "users.json"
    observer, admin = _add(users_file, "olga", "observer"), _add(users_file, "root", "admin")
    server = Server(served, "--users-file", users_file)
    try:
        _as(browser, server, observer)
        _until(lambda: browser.find_elements("css selector", "#queue-table tbody tr"), None, "the queue")
        assert not browser.find_elements("css selector", "#queue-table button.start")  # an observer starts nothing
        _as(browser, server, admin)
        button = _until(
            lambda: browser.find_elements("css selector", "#queue-table button.start"), None, "the admin's start button"
        )
        button[0].click()
        action = _until(
            lambda: browser.execute_script("return (window.labfluxPeople || {}).action"), None, "the start's answer"
        )
        assert action["status"] == 200, action
        pid = action["body"]["pid"]
        assert "started by root" in _until(
            lambda: (browser.find_elements("css selector", "#queue-table tbody tr") or [None])[0].text,
            None,
            "the queue saying it started",
        )
        # the run shows up in the list and runs to the end in its own process (not the server's)
        assert pid != server.proc.pid
        run_dir = _until(
            lambda: next((p for p in served.iterdir() if (p / "manifest.json").exists()), None),
            None,
            "the run's folder",
        )

        def complete():
            try:
                return json.loads((run_dir / "manifest.json").read_text()).get("status") == "complete"
            except (OSError, ValueError):
                return False

        alive = _Pid(pid)
        _until(complete, alive, "the queued run complete")
        logged = [json.loads(line) for line in (served / ACTIONS_LOG_NAME).read_text().splitlines()]
        assert [(a["who"], a["role"], a["action"], a["target"], a["outcome"]) for a in logged] == [
            ("root", "admin", "start", "short.toml", "started")
        ]
        # a second start of the same file is refused: it was claimed once
        assert _post(browser, "/api/queue/start") == 400  # no name
        status = browser.execute_async_script(
            "const done = arguments[arguments.length - 1];"
            "const t = document.querySelector('meta[name=\"labflux-operator-token\"]').content;"
            "fetch('/api/queue/start', {method: 'POST', headers: {'Content-Type': 'application/json',"
            " 'X-Labflux-Token': t}, body: JSON.stringify({name: 'short.toml'})}).then((r) => done(r.status));"
        )
        assert status == 409
    finally:
        server.close()


class _Pid:
    """A process that is not this one's child, as ``_until`` waits on one (``poll()``)."""

    def __init__(self, pid: int):
        self.pid = pid

    def poll(self):
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return 0
        try:  # a zombie of the server's is gone too
            with open(f"/proc/{self.pid}/stat") as f:
                return 0 if f.read().split(") ", 1)[1].startswith("Z") else None
        except OSError:
            return None
