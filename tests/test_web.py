"""``labflux serve`` over HTTP: the token on every request, run ids and file paths that never
leave the served folders, the JSON API, the operator's confirmation (the only write), and the
live stream, against a real server for the parts a test client cannot show."""

from __future__ import annotations

import io
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
pytest.importorskip("httpx", reason="httpx (the test extra) is not installed")

import warnings  # noqa: E402

import httpx  # noqa: E402

with warnings.catch_warnings():  # newer Starlette would rather have httpx2; httpx serves the same
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient  # noqa: E402

from conftest import ROOT, ConsoleAtTheSimulatedRig, run_labflux, sigint_default
from journal_edits import hold_run_lock
from labflux.store.confirm import claim_confirmation, confirmation_path, read_confirmation  # noqa: E402
from labflux.web.app import create_app  # noqa: E402
from serve_helpers import Server  # noqa: E402

TOKEN = "t0k3n-" + "a" * 40
BEARER = {"Authorization": f"Bearer {TOKEN}"}


def _client(runs: Path, allow_operator: bool = False) -> TestClient:
    return TestClient(create_app([runs], TOKEN, 8765, allow_operator), base_url="http://127.0.0.1:8765")


def _tree(folder: Path) -> dict:
    """Every path under ``folder`` with its size and modification time."""
    return {str(p.relative_to(folder)): (p.lstat().st_size, p.lstat().st_mtime_ns) for p in folder.rglob("*")}


def _make_waiting(run_dir: Path, wait: int = 0) -> None:
    """Make the run look like a running one whose operator step waits for a person."""
    from labflux.store import RunStore

    store = RunStore.open_existing(run_dir)
    store.update_manifest(status="running")  # as the run does: its checksum journaled
    store.journal("resumed", first_step=3)  # through the store: the journal's chain goes on
    store.journal("operator_waiting", step=3, wait=wait, kind="refill", message="Refill the vessel to 90 layers")
    store.close()
    hold_run_lock(run_dir)  # as the process running it would: a live run, not a stopped one


# -- the token ----------------------------------------------------------------------------------
ENDPOINTS = ["/", "/runs/{id}", "/runs/{id}/files/manifest.json", "/static/run.js", "/api/runs", "/api/runs/{id}",
             "/api/stream", "/api/runs/{id}/stream"]


@pytest.mark.parametrize("path", ENDPOINTS)
def test_without_the_token_every_endpoint_answers_401_and_shows_nothing_of_a_run(runs, path):
    run_id = next(runs.iterdir()).name
    with _client(runs) as client:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"},
                        {"Cookie": "labflux_token_8765=wrong"}, {"Cookie": f"labflux_token_9999={TOKEN}"}):
            res = client.get(path.format(id=run_id), headers=headers)
            assert res.status_code == 401, (path, headers)
            assert run_id not in res.text and "quickstart" not in res.text
        res = client.get(path.format(id=run_id) + "?token=" + TOKEN[:-1], follow_redirects=False)
        assert res.status_code == 401


def test_the_token_in_the_query_sets_an_httponly_strict_cookie_and_leaves_the_address(runs):
    with _client(runs) as client:
        res = client.get(f"/?token={TOKEN}&x=1", follow_redirects=False)
        assert res.status_code == 303 and res.headers["location"] == "/?x=1"
        cookie = res.headers["set-cookie"]
        assert "labflux_token_8765=" in cookie and "HttpOnly" in cookie and "samesite=strict" in cookie.lower()
        assert client.get("/api/runs").status_code == 200  # the cookie, from now on


def test_a_bearer_token_works_for_scripts(runs):
    with _client(runs) as client:
        res = client.get("/api/runs", headers=BEARER)
        assert res.status_code == 200 and res.json()["runs"][0]["status"] == "complete"


def test_the_pages_forbid_framing_and_foreign_scripts(runs):
    with _client(runs) as client:
        res = client.get("/", headers=BEARER)
        csp = res.headers["content-security-policy"]
        assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
        assert res.headers["cache-control"] == "no-store" and res.headers["x-content-type-options"] == "nosniff"
        page = client.get(f"/runs/{next(runs.iterdir()).name}", headers=BEARER).text
        assert "http://" not in page and "https://" not in page  # nothing from elsewhere (no CDN)
        assert TOKEN not in page  # the token is put in the page only with --allow-operator


# -- ids and paths ------------------------------------------------------------------------------
@pytest.mark.parametrize("path", [
    "/runs/../../etc/passwd", "/runs/%2e%2e/files/etc/passwd", "/runs/..%2f..%2fetc/files/passwd",
    "/runs/{id}/files/../manifest.json", "/runs/{id}/files/%2e%2e/%2e%2e/etc/passwd",
    "/runs/{id}/files/..%2f..%2fetc%2fpasswd", "/runs/{id}/files//etc/passwd", "/runs/{id}/files/data/../../x",
    "/runs/{id}/files/.hidden", "/runs/{id}/files/data", "/runs/{id}/files/", "/api/runs/..",
    "/api/runs/%2e%2e%2f%2e%2e%2fetc", "/runs/{id}x", "/api/runs/{id}/../../served", "/static/../app.py",
    "/static/%2e%2e/app.py", "/static/../../catalog.py", "/static/index.html",
])
def test_ids_and_paths_from_a_url_never_leave_the_served_folders(runs, path):
    run_id = next(runs.iterdir()).name
    (runs.parent / "secret.txt").write_text("not for the web")
    (runs / run_id / ".hidden").write_text("dot file")
    with _client(runs) as client:
        res = client.get(path.format(id=run_id), headers=BEARER)
        assert res.status_code == 404, (path, res.status_code, res.text[:200])
        assert "not for the web" not in res.text and "root:" not in res.text


def test_a_symlink_out_of_the_served_folder_is_not_followed(runs, tmp_path):
    run_id = next(runs.iterdir()).name
    outside = tmp_path / "outside"
    shutil.copytree(runs / run_id, outside / "elsewhere-run")
    (outside / "secret.txt").write_text("not for the web")
    os.symlink(outside / "elsewhere-run", runs / "linked-run")  # a run folder that points out
    os.symlink(outside / "secret.txt", runs / run_id / "secret.txt")  # a file that points out
    os.symlink(outside, runs / run_id / "data" / "more")  # a folder that points out
    os.symlink(runs / run_id / "manifest.json", runs / run_id / "inside-link.json")  # a link, even inside
    with _client(runs) as client:
        ids = [r["id"] for r in client.get("/api/runs", headers=BEARER).json()["runs"]]
        assert ids == [run_id]
        assert client.get("/api/runs/linked-run", headers=BEARER).status_code == 404
        assert client.get("/runs/linked-run", headers=BEARER).status_code == 404
        files = client.get(f"/api/runs/{run_id}", headers=BEARER).json()["files"]
        assert "manifest.json" in files
        assert not [f for f in files if "secret" in f or f.startswith("data/more") or "inside-link" in f]
        for rel in ("secret.txt", "data/more/secret.txt", "inside-link.json"):
            res = client.get(f"/runs/{run_id}/files/{rel}", headers=BEARER)
            assert res.status_code == 404 and "not for the web" not in res.text


def test_a_symlinked_run_inside_the_served_folder_is_served(runs):
    run_id = next(runs.iterdir()).name
    os.symlink(runs / run_id, runs / "alias")
    with _client(runs) as client:
        assert {r["id"] for r in client.get("/api/runs", headers=BEARER).json()["runs"]} == {run_id, "alias"}


def test_only_the_listed_endpoints_answer(runs):
    run_id = next(runs.iterdir()).name
    with _client(runs, allow_operator=True) as client:
        for path in ("/admin", "/api", "/api/runs/x/y", "/runs", "/docs", "/openapi.json", "/static/"):
            assert client.get(path, headers=BEARER).status_code == 404, path
        for method, path in (("POST", "/api/runs"), ("DELETE", f"/api/runs/{run_id}"), ("PUT", "/"),
                             ("POST", f"/runs/{run_id}/files/manifest.json"), ("GET", f"/api/runs/{run_id}/operator")):
            assert client.request(method, path, headers=BEARER).status_code == 405, (method, path)


# -- the JSON API -------------------------------------------------------------------------------
def test_the_list_has_what_the_page_shows(runs):
    with _client(runs) as client:
        (row,) = client.get("/api/runs", headers=BEARER).json()["runs"]
    assert row["protocol"] == "quickstart" and row["backend"] == "sim" and row["status"] == "complete"
    assert row["acquisitions_done"] == row["n_acquisitions"] == 4
    assert 0 < row["lab_done_s"] <= row["lab_estimate_s"] * 1.1 and row["eta_s"] == 0
    assert row["started_utc"].startswith("20") and row["flagged"] == [] and row["operator_waiting"] is False


def test_a_run_has_what_watch_shows(runs):
    from labflux.watch.frame import read_frame

    run_id = next(runs.iterdir()).name
    frame = read_frame(runs / run_id)
    with _client(runs) as client:
        run = client.get(f"/api/runs/{run_id}", headers=BEARER).json()
    assert run["eta_s"] == frame.eta_s and run["lab_done_s"] == pytest.approx(frame.lab_done_s)
    assert [p["point"] for p in run["points"]] == [p.point for p in frame.points]
    assert run["points"][0]["flux_kg_s"] == pytest.approx(frame.points[0].flux_kg_s)
    current = run["current"]
    assert current["stem"] == frame.current.stem
    assert current["fit"]["flux_kg_s"] == pytest.approx(frame.current.fit.flux_kg_s)
    assert len(current["t_s"]) == len(current["mass_kg"]) == frame.current.t_s.size
    assert any("Φ" in line for line in run["log_tail"])
    assert "summary.csv" in run["files"] and "journal.jsonl" in run["files"]
    assert run["operator"] is None and run["analysis"] == {"report": None, "figures": []}


def test_a_run_file_is_served_as_text_or_a_download_never_as_a_page(runs):
    run_id = next(runs.iterdir()).name
    (runs / run_id / "notes.html").write_text("<script>alert(1)</script>")
    with _client(runs) as client:
        res = client.get(f"/runs/{run_id}/files/summary.csv", headers=BEARER)
        assert res.status_code == 200 and res.headers["content-type"].startswith("text/plain")
        assert res.text.splitlines()[0].replace('"', "").startswith("point,setup,")
        res = client.get(f"/runs/{run_id}/files/notes.html", headers=BEARER)
        assert res.headers["content-type"] == "application/octet-stream"
        assert res.headers["content-disposition"].startswith("attachment")


def test_a_folder_that_is_not_a_run_is_not_listed_and_a_torn_one_says_so(runs):
    (runs / "not-a-run").mkdir()
    (runs / "torn").mkdir()
    (runs / "torn" / "manifest.json").write_text("{not json")
    with _client(runs) as client:
        rows = {r["id"]: r for r in client.get("/api/runs", headers=BEARER).json()["runs"]}
        assert "not-a-run" not in rows and rows["torn"]["status"] == "unreadable"
        assert "unreadable manifest" in rows["torn"]["error"]
        assert client.get("/api/runs/torn", headers=BEARER).json()["status"] == "unreadable"


def test_serving_reads_and_never_writes(runs):
    run_id = next(runs.iterdir()).name
    before = _tree(runs)
    with _client(runs, allow_operator=True) as client:
        for path in ("/", f"/runs/{run_id}", "/api/runs", f"/api/runs/{run_id}", f"/runs/{run_id}/files/summary.csv"):
            assert client.get(path, headers=BEARER).status_code == 200
        assert client.post(f"/api/runs/{run_id}/operator", headers=BEARER, json={"wait": 0}).status_code == 409
    assert _tree(runs) == before


# -- the operator's confirmation ----------------------------------------------------------------
def test_the_operator_post_confirms_a_waiting_step_once_and_records_who(runs):
    run_id = next(runs.iterdir()).name
    _make_waiting(runs / run_id, wait=2)
    with _client(runs, allow_operator=True) as client:
        run = client.get(f"/api/runs/{run_id}", headers=BEARER).json()
        assert run["operator"]["message"] == "Refill the vessel to 90 layers" and run["operator"]["wait"] == 2
        assert client.post(f"/api/runs/{run_id}/operator", headers=BEARER, json={"wait": 1}).status_code == 409
        res = client.post(f"/api/runs/{run_id}/operator", headers={"X-Labflux-Token": TOKEN}, json={"wait": 2})
        assert res.status_code == 200 and res.json()["by"] == "web"
        again = client.post(f"/api/runs/{run_id}/operator", headers=BEARER, json={"wait": 2})
        assert again.status_code == 409  # the first confirmation counts, once
        assert client.get(f"/api/runs/{run_id}", headers=BEARER).json()["operator"]["confirmed"]["by"] == "web"
    confirmed = read_confirmation(runs / run_id, 2)
    assert confirmed["by"] == "web" and confirmed["address"]


def test_the_operator_post_needs_allow_operator_and_the_token_in_a_header(runs):
    run_id = next(runs.iterdir()).name
    _make_waiting(runs / run_id)
    with _client(runs, allow_operator=False) as client:
        assert client.post(f"/api/runs/{run_id}/operator", headers=BEARER, json={"wait": 0}).status_code == 403
    with _client(runs, allow_operator=True) as client:
        client.get(f"/?token={TOKEN}", follow_redirects=False)
        client.cookies.set("labflux_token_8765", TOKEN)
        # a cross-site form carries the cookie, never a header: refused
        res = client.post(f"/api/runs/{run_id}/operator", data={"wait": "0"})
        assert res.status_code == 403
        assert client.post(f"/api/runs/{run_id}/operator?token={TOKEN}", json={"wait": 0}).status_code == 403
        for body in (b"not json", b'{"wait": "0"}', b'{"wait": true}', b"[]"):
            assert client.post(f"/api/runs/{run_id}/operator", headers=BEARER, content=body).status_code == 400
    assert read_confirmation(runs / run_id, 0) is None
    with _client(runs, allow_operator=True) as client:
        assert "labflux-operator-token\" content=\"" + TOKEN in client.get(f"/runs/{run_id}", headers=BEARER).text


def test_a_confirmation_is_made_once_and_never_follows_a_symlink(tmp_path):
    assert claim_confirmation(tmp_path, 3, "console")
    assert not claim_confirmation(tmp_path, 3, "web")
    assert read_confirmation(tmp_path, 3)["by"] == "console"
    target = tmp_path / "elsewhere"
    os.symlink(target, confirmation_path(tmp_path, 4))
    assert not claim_confirmation(tmp_path, 4, "web") and not target.exists()
    with pytest.raises(ValueError):
        confirmation_path(tmp_path, -1)
    with pytest.raises(ValueError):
        claim_confirmation(tmp_path, 5, "someone")


def _step():
    from labflux.hal import OperatorStep, SetupSI

    setup = SetupSI(0, "s", 6.4e-3, 0.91e-3, 1500.0, 2500.0)
    return OperatorStep("refill", "Refill the vessel to 90 layers", setup, 90.0)


def test_the_console_prompt_goes_on_when_the_web_confirms_first(tmp_path):
    from labflux.backends.operators import ConsoleOperator
    from labflux.store.confirm import ConfirmationDoor

    read_end, write_end = os.pipe()  # a person at the console who does not press Enter
    out = io.StringIO()
    operator = ConsoleOperator(os.fdopen(read_end), out)
    operator.poll_s = 0.01
    door = ConfirmationDoor(tmp_path, 0)
    threading.Timer(0.05, lambda: claim_confirmation(tmp_path, 0, "web", "192.0.2.7")).start()
    operator.perform(_step(), door)
    assert "Confirmed on the web page from 192.0.2.7" in out.getvalue()
    # Enter pressed after the page confirmed is not taken for the next step
    os.write(write_end, b"\n")
    for _ in range(1000):  # until the console's reader has the line (it reads in its own thread)
        if operator._lines.qsize():
            break
        threading.Event().wait(0.01)
    door1 = ConfirmationDoor(tmp_path, 1)
    threading.Timer(0.3, lambda: claim_confirmation(tmp_path, 1, "web", "192.0.2.7")).start()
    operator.perform(_step(), door1)
    assert read_confirmation(tmp_path, 1)["by"] == "web"
    os.close(write_end)


def test_enter_at_the_console_first_counts_and_the_page_is_then_too_late(tmp_path):
    from labflux.backends.operators import ConsoleOperator
    from labflux.store.confirm import ConfirmationDoor

    ConsoleOperator(io.StringIO("\n"), io.StringIO()).perform(_step(), ConfirmationDoor(tmp_path, 0))
    assert read_confirmation(tmp_path, 0)["by"] == "console"
    assert not claim_confirmation(tmp_path, 0, "web", "192.0.2.7")


def test_closed_console_input_still_stops_the_run_when_nobody_confirms(tmp_path):
    from labflux.backends.operators import ConsoleOperator
    from labflux.errors import RigFault
    from labflux.store.confirm import ConfirmationDoor

    with pytest.raises(RigFault, match="input is closed"):
        ConsoleOperator(io.StringIO(""), io.StringIO()).perform(_step(), ConfirmationDoor(tmp_path, 0))


@pytest.mark.timeout(120)
def test_a_run_journals_the_web_confirmation_and_its_address(tmp_path):
    """The runner's side: the step waits, the page confirms, the journal says so."""
    import tomllib

    from conftest import SMALL_PROTOCOL
    from labflux.backends.operators import ConsoleOperator
    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import ProtocolSpec
    from labflux.running.manifest import new_manifest
    from labflux.running.runner import Runner
    from labflux.sim.rig import build_sim_rig
    from labflux.store import RunStore, read_journal

    protocol = ProtocolSpec.model_validate(tomllib.loads(SMALL_PROTOCOL)).with_overrides(repeats=1, acquisition_s=10)
    rig = build_sim_rig()
    read_end, write_end = os.pipe()  # nobody presses Enter
    console = ConsoleOperator(os.fdopen(read_end), io.StringIO())
    console.poll_s = 0.01
    rig.operator = ConsoleAtTheSimulatedRig(console, rig.state)  # the person also does what the step says
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, protocol.name, new_manifest(plan, "small", "x", rig, "continuum"))
    stop = threading.Event()

    def person_at_home():  # confirms each step as it shows up, as the page would
        while not stop.is_set():
            events = read_journal(store.run_dir)
            waiting = [e["wait"] for e in events if e["event"] == "operator_waiting"]
            done = {e["wait"] for e in events if e["event"] == "operator_confirmed"}
            for wait in waiting:
                if wait not in done:
                    claim_confirmation(store.run_dir, wait, "web", "198.51.100.4")
            stop.wait(0.01)

    helper = threading.Thread(target=person_at_home, daemon=True)
    helper.start()
    try:
        Runner(plan, rig, store).run()
    finally:
        stop.set()
        helper.join(5)
        os.close(write_end)
    events = read_journal(store.run_dir)
    waits = [e for e in events if e["event"] == "operator_waiting"]
    confirmed = [e for e in events if e["event"] == "operator_confirmed"]
    assert len(waits) == len(plan.operator_steps) == len(confirmed) and waits
    assert [e["wait"] for e in confirmed] == list(range(len(waits)))
    assert all(e["by"] == "web" and e["address"] == "198.51.100.4" for e in confirmed)
    assert waits[0]["operator_step"]["kind"] == waits[0]["kind"]


# -- the command --------------------------------------------------------------------------------
def test_a_token_file_is_made_private_and_reused(tmp_path):
    from labflux.errors import UserError
    from labflux.web.auth import load_or_create_token

    path = tmp_path / "token"
    token = load_or_create_token(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and load_or_create_token(path) == token
    path.chmod(0o644)
    with pytest.raises(UserError, match="others may read it"):
        load_or_create_token(path)
    path.chmod(0o600)
    path.write_text("short\n")
    with pytest.raises(UserError, match="holds no token"):
        load_or_create_token(path)


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    res = run_labflux("serve", tmp_path / "nosuch", "--port", "0", timeout=60)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and "no such folder of runs" in res.stderr
    res = run_labflux("serve", tmp_path, "--port", "70000", timeout=60)
    assert res.returncode == 2 and "--port 70000" in res.stderr and "Traceback" not in res.stderr


def test_without_the_web_extra_the_command_says_how_to_get_it(tmp_path):
    script = ("import sys; sys.modules['starlette'] = None\n"
              "from labflux.cli import main; sys.exit(main(['serve', sys.argv[1]]))")
    res = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=sigint_default)
    assert res.returncode == 2 and "pip install 'labflux[web]'" in res.stderr and "Traceback" not in res.stderr


@pytest.fixture
def server(runs):
    s = Server(runs)
    yield s
    s.close()


@pytest.mark.timeout(90)
def test_the_stream_sends_a_run_again_when_its_folder_changes(server, runs):
    run_id = next(runs.iterdir()).name
    headers = {"Authorization": f"Bearer {server.token}"}
    assert httpx.get(server.base + "/api/runs", timeout=10).status_code == 401
    with httpx.stream("GET", f"{server.base}/api/runs/{run_id}/stream", headers=headers, timeout=30) as res:
        assert res.status_code == 200 and res.headers["content-type"].startswith("text/event-stream")
        lines = res.iter_lines()
        (first,) = _events_from(lines, 1)
        assert first["status"] == "complete" and first["operator"] is None
        _make_waiting(runs / run_id)  # the run's journal gets a line: the page hears of it
        (second,) = _events_from(lines, 1)
        assert second["status"] == "running" and second["operator"]["message"] == "Refill the vessel to 90 layers"


def _events_from(lines, n: int) -> list[dict]:
    found, data = [], []
    for line in lines:
        if line.startswith("data: "):
            data.append(line[6:])
        elif line == "" and data:
            found.append(json.loads("\n".join(data)))
            data = []
            if len(found) == n:
                break
    return found


@pytest.mark.timeout(90)
def test_the_server_prints_one_url_and_the_token_file_keeps_it(runs, tmp_path):
    token_file = tmp_path / "token"
    first = Server(runs, "--token-file", token_file)
    try:
        assert first.url.startswith("http://127.0.0.1:") and first.token == token_file.read_text().strip()
        res = httpx.get(first.url, timeout=10, follow_redirects=False)
        assert res.status_code == 303 and "HttpOnly" in res.headers["set-cookie"]
        assert first.token not in "".join(first.lines[:-1])  # printed once, in the URL
    finally:
        first.close()
    second = Server(runs, "--token-file", token_file)
    try:
        assert second.token == first.token
    finally:
        second.close()


def test_a_run_lists_its_files_in_its_folders_and_the_list_changes_when_its_process_ends(runs):
    from labflux.web.catalog import Catalog, run_files

    catalog = Catalog([runs])
    (ref,) = catalog.runs()
    rel = [p.relative_to(ref.path) for p in ref.path.rglob("*") if p.is_file()]
    on_disk = sorted(str(r) for r in rel if len(r.parts) <= 4 and not any(part.startswith(".") for part in r.parts))
    listed = run_files(ref)
    assert listed == on_disk and any(name.startswith("data/") for name in listed)
    before = catalog.signature()
    hold_run_lock(ref.path)  # a process running it: the page must hear that it is no longer stopped
    assert catalog.signature() != before


def test_serving_no_folder_is_refused_in_one_line(tmp_path):
    from labflux.errors import UserError
    from labflux.web.catalog import Catalog

    with pytest.raises(UserError, match="^no folder of runs to serve$"):
        Catalog([])
    with pytest.raises(UserError, match="no such folder of runs"):
        Catalog([tmp_path / "nosuch"])
