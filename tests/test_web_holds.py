"""``labflux serve`` holds against hostile clients (issue 30): one token value a request, a weak
token file refused, bodies bounded in size and depth, an error answered without a traceback,
no server path in an answer, only a run's own files served (no hard link out), a renamed run
folder listed, not lost; against a real server: idle connections closed and bounded, a 401
closing its connection, live streams bounded per client; and the list stream's cost shared.

Waits count what the server did (a connection closed, an event sent); the socket timeouts are
backstops, never the measure."""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import socket
import time
import warnings
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
pytest.importorskip("httpx", reason="httpx (the test extra) is not installed")

import httpx  # noqa: E402

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient  # noqa: E402

from conftest import run_labflux  # noqa: E402
from labflux.web.app import create_app  # noqa: E402
from serve_helpers import Server  # noqa: E402

TOKEN = "Xq3v9L-2bTzR8mWc4Kd7HsPj0YfNaE6uGi1oVwQeZl5"
BEARER = {"Authorization": f"Bearer {TOKEN}"}
#: A backstop for a socket read [s]: a wait ends when the server acts, long before this.
BACKSTOP_S = 60


def _client(runs: Path, allow_operator: bool = False) -> TestClient:
    return TestClient(create_app([runs], TOKEN, 8765, allow_operator), base_url="http://127.0.0.1:8765")


def _strings(x):
    if isinstance(x, str):
        yield x
    elif isinstance(x, dict):
        for v in x.values():
            yield from _strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _strings(v)


# -- the token -----------------------------------------------------------------------------------
def test_a_request_carries_one_token_value(runs):
    with _client(runs) as client:
        res = client.get(f"/api/runs?token=bad&token={TOKEN}", follow_redirects=False)
        assert res.status_code == 400 and "one token value" in res.text
        res = client.get(f"/api/runs?token={TOKEN}&token=bad", follow_redirects=False)
        assert res.status_code == 400
        res = client.get("/api/runs", headers={**BEARER, "Cookie": "labflux_token_8765=bad"})
        assert res.status_code == 400 and "quickstart" not in res.text
        res = client.get("/api/runs", headers={"Authorization": "Bearer bad", "X-Labflux-Token": TOKEN})
        assert res.status_code == 400
        assert client.get("/api/runs", headers=BEARER).status_code == 200


@pytest.mark.parametrize(
    "weak",
    [
        "a" * 40,
        "password" * 5,
        "abcdefghijklmnopqrstuvwxyzABCDEFGHIJ",
        "0123456789" * 4,
        "correct-horse-battery-staple-correct",
    ],
)
def test_a_token_file_with_less_than_128_bits_is_refused_in_one_line(tmp_path, weak):
    from labflux.errors import UserError
    from labflux.web.auth import load_or_create_token

    path = tmp_path / "token"
    path.write_text(weak + "\n")
    path.chmod(0o600)
    with pytest.raises(UserError, match="too easy to guess"):
        load_or_create_token(path)
    res = run_labflux("serve", tmp_path, "--port", "0", "--token-file", path, timeout=60)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and "128" in res.stderr


def test_random_tokens_of_128_bits_are_kept(tmp_path):
    import secrets

    from labflux.web.auth import load_or_create_token

    path = tmp_path / "token"
    for token in (secrets.token_hex(16), secrets.token_urlsafe(24), secrets.token_urlsafe(32)):
        path.write_text(token + "\n")
        path.chmod(0o600)
        assert load_or_create_token(path) == token


# -- bodies and errors ---------------------------------------------------------------------------
def test_a_body_too_large_is_413_and_one_nested_too_deep_400(runs, capfd):
    run_id = next(runs.iterdir()).name
    url = f"/api/runs/{run_id}/operator"
    with _client(runs, allow_operator=True) as client:
        res = client.post(url, headers=BEARER, content=b'{"wait": 0, "x": "' + b"y" * 100_000 + b'"}')
        assert res.status_code == 413
        res = client.post(url, headers=BEARER, content=(b"y" * 1000 for _ in range(200)))  # chunked: no length
        assert res.status_code == 413
        deep = '{"wait": ' + "[" * 1000 + "]" * 1000 + "}"
        res = client.post(url, headers=BEARER, content=deep.encode())
        assert res.status_code == 400 and "nests deeper" in res.json()["error"]
        res = client.post(url, headers=BEARER, content=("[" * 100_000).encode())
        assert res.status_code == 413
        res = client.post(url, headers=BEARER, json={"wait": 0})
        assert res.status_code == 409  # a good body still reaches the step check
    err = capfd.readouterr().err
    assert "Traceback" not in err


def test_an_error_in_the_app_is_500_with_one_line_and_no_traceback(runs, capfd, monkeypatch):
    import labflux.web.app as app_module

    def broken(*a, **k):
        raise RuntimeError("the disk said no")

    monkeypatch.setattr(app_module, "read_detail", broken)
    run_id = next(runs.iterdir()).name
    with _client(runs) as client:
        res = client.get(f"/api/runs/{run_id}", headers=BEARER)
    assert res.status_code == 500 and "Traceback" not in res.text and "disk" not in res.text
    err = capfd.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "the disk said no" in err


# -- what an answer shows ------------------------------------------------------------------------
def test_no_answer_names_a_path_on_the_server(runs):
    run_id = next(runs.iterdir()).name
    (runs / "torn").mkdir()
    (runs / "torn" / "manifest.json").write_text("{not json")
    with open(runs / run_id / "run.log", "a") as f:
        f.write(f"resume it: labflux run --resume {runs / run_id}\nsee {Path.home() / 'notes' / 'rig.toml'}\n")
    with _client(runs) as client:
        listed = client.get("/api/runs", headers=BEARER).json()
        one = client.get(f"/api/runs/{run_id}", headers=BEARER).json()
        torn = client.get("/api/runs/torn", headers=BEARER).json()
    for answer in (listed, one, torn):
        for s in _strings(answer):
            assert str(runs) not in s and os.path.realpath(runs) not in s and str(Path.home()) not in s, s
    assert "unreadable manifest" in {r["id"]: r for r in listed["runs"]}["torn"]["error"]
    assert any(f"--resume {run_id}" in line for line in one["log_tail"])


def test_a_hard_link_to_a_file_outside_the_run_is_not_served(runs, tmp_path):
    run_id = next(runs.iterdir()).name
    secret = tmp_path / "secret.txt"
    secret.write_text("not for the web")
    os.link(secret, runs / run_id / "data" / "p000_r00_copy.csv")
    with _client(runs) as client:
        files = client.get(f"/api/runs/{run_id}", headers=BEARER).json()["files"]
        assert "data/p000_r00_copy.csv" not in files and "manifest.json" in files
        res = client.get(f"/runs/{run_id}/files/data/p000_r00_copy.csv", headers=BEARER)
        assert res.status_code == 404 and "not for the web" not in res.text
        assert client.get(f"/runs/{run_id}/files/manifest.json", headers=BEARER).status_code == 200


def test_a_run_folder_renamed_outside_the_pattern_is_listed_as_not_a_run_folder(runs):
    run_id = next(runs.iterdir()).name
    shutil.copytree(runs / run_id, runs / "my run (copy)")
    (runs / "no-manifest here").mkdir()
    with _client(runs) as client:
        rows = {r["id"]: r for r in client.get("/api/runs", headers=BEARER).json()["runs"]}
        assert rows[run_id]["status"] == "complete"
        stray = rows["my run (copy)"]
        assert stray["status"] == "not a labflux run folder" and "rename" in stray["reason"]
        assert "no-manifest here" not in rows
        assert client.get("/api/runs/my%20run%20(copy)", headers=BEARER).status_code == 404


# -- the list stream, shared ---------------------------------------------------------------------
def test_the_list_stream_reads_once_a_change_however_many_clients_watch():
    from labflux.web.feeds import Feed

    state = {"sig": 0, "reads": 0}

    def payload():
        state["reads"] += 1
        return [{"id": "r", "n": state["sig"]}]

    async def main():
        feed = Feed(lambda: state["sig"], payload, lambda p: False, wrap="runs", poll_s=0.005)
        got: list[list[bytes]] = [[] for _ in range(50)]

        async def client(i):
            async for chunk in feed.subscribe():
                got[i].append(chunk)
                if len(got[i]) == 4:
                    return

        tasks = [asyncio.create_task(client(i)) for i in range(50)]
        for change in range(1, 4):  # each change once every client has the one before
            while not all(len(g) >= change for g in got):
                await asyncio.sleep(0.005)
            state["sig"] = change
        await asyncio.gather(*tasks)
        return got, feed

    got, feed = asyncio.run(main())
    assert state["reads"] == feed.reads == 4  # one read a change, not one a client
    assert all(g == got[0] for g in got) and all(len(g) == 4 for g in got)
    assert all(a is b for g in got for a, b in zip(g, got[0], strict=True))  # the same bytes, encoded once
    assert feed.subscribers == 0


def test_a_list_stream_that_fails_to_read_once_goes_on(capfd):
    from labflux.web.feeds import Feed

    state = {"sig": 0, "fail": True}

    def payload():
        if state["fail"]:
            state["fail"] = False
            raise OSError("a folder mid-rename")
        return [{"id": "r"}]

    async def main():
        feed = Feed(lambda: state["sig"], payload, lambda p: False, wrap="runs", poll_s=0.005)
        async for chunk in feed.subscribe():
            return chunk

    assert asyncio.run(main()) == b'data: {"runs": [{"id": "r"}]}\n\n'
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "a folder mid-rename" in err and "Traceback" not in err


# -- a real server -------------------------------------------------------------------------------
def _host_port(server: Server) -> tuple[str, int]:
    host, _, port = server.base.removeprefix("http://").rpartition(":")
    return host, int(port)


def _closed_by_server(sock: socket.socket) -> bool:
    """Read until the server closes (True) or the backstop (False); what came is dropped."""
    sock.settimeout(BACKSTOP_S)
    try:
        while sock.recv(4096):
            pass
        return True
    except TimeoutError:
        return False
    except OSError:  # reset: closed too
        return True


@pytest.mark.timeout(180)
def test_idle_connections_without_the_token_are_closed_and_do_not_block_a_token_holder(runs):
    server = Server(runs, "--max-connections", "20")
    idle: list[socket.socket] = []
    try:
        address = _host_port(server)
        for _ in range(60):  # three times what it may hold, none sending a byte
            idle.append(socket.create_connection(address, timeout=BACKSTOP_S))
        res = httpx.get(
            server.base + "/api/runs", headers={"Authorization": f"Bearer {server.token}"}, timeout=BACKSTOP_S
        )
        assert res.status_code == 200 and res.json()["runs"][0]["status"] == "complete"
        assert all(_closed_by_server(s) for s in idle)  # the oldest to make room, the rest once their time is up
        # a request without the token is answered 401 and its connection closed at once
        raw = socket.create_connection(address, timeout=BACKSTOP_S)
        raw.sendall(b"GET /api/runs HTTP/1.1\r\nHost: x\r\n\r\n")
        raw.settimeout(BACKSTOP_S)
        answer = b""
        while chunk := raw.recv(4096):
            answer += chunk
        assert answer.startswith(b"HTTP/1.1 401") and b"quickstart" not in answer
        raw.close()
    finally:
        for s in idle:
            s.close()
        server.close()
    err = server.proc.stderr.read()
    assert "Traceback" not in err and err.count("\n") <= 2, err[:2000]


@pytest.mark.timeout(180)
def test_a_client_holds_at_most_its_limit_of_live_streams(runs):
    server = Server(runs, "--max-streams-per-client", "2")
    headers = {"Authorization": f"Bearer {server.token}"}
    try:
        with httpx.Client(base_url=server.base, headers=headers, timeout=BACKSTOP_S) as c:
            with c.stream("GET", "/api/stream") as first, c.stream("GET", "/api/stream") as second:
                assert first.status_code == second.status_code == 200
                lines = first.iter_lines()  # kept: a line iterator dropped closes its response
                assert next(lines).startswith("data: ")
                third = c.get("/api/stream")
                assert third.status_code == 429 and "--max-streams-per-client" in third.text
                assert c.get("/api/runs").status_code == 200  # plain calls go on
            # both closed: streams are counted back (the server notices the close on its next send)
            for _ in range(200):
                with c.stream("GET", "/api/stream") as again:
                    if again.status_code == 200:
                        break
                time.sleep(0.05)
            assert again.status_code == 200
    finally:
        server.close()


# -- the console offers the page only where a server can take the step ---------------------------
def _step():
    from labflux.hal import OperatorStep, SetupSI

    return OperatorStep(
        "refill", "Refill the vessel to 90 layers", SetupSI(0, "s", 6.4e-3, 0.91e-3, 1500.0, 2500.0), 90.0
    )


def test_the_console_offers_the_web_page_only_while_a_server_can_confirm(tmp_path):
    import io

    from labflux.backends.operators import ConsoleOperator
    from labflux.store.confirm import ConfirmationDoor, offer_confirmations, read_confirmation

    run_dir = tmp_path / "run-1"
    run_dir.mkdir()
    out = io.StringIO()
    ConsoleOperator(io.StringIO("\n"), out).perform(_step(), ConfirmationDoor(run_dir, 0))
    assert "web page" not in out.getvalue() and read_confirmation(run_dir, 0)["by"] == "console"

    fd = offer_confirmations(tmp_path)  # as labflux serve --allow-operator does for its folders
    try:
        out = io.StringIO()
        ConsoleOperator(io.StringIO("\n"), out).perform(_step(), ConfirmationDoor(run_dir, 1))
        assert "or confirm it on the run's web page" in out.getvalue()
    finally:
        os.close(fd)
    out = io.StringIO()
    ConsoleOperator(io.StringIO("\n"), out).perform(_step(), ConfirmationDoor(run_dir, 2))
    assert "web page" not in out.getvalue()  # the server is gone: not offered again


def test_a_server_started_during_the_wait_is_said_and_its_confirmation_counts(tmp_path):
    import io
    import threading

    from labflux.backends.operators import ConsoleOperator
    from labflux.store.confirm import ConfirmationDoor, claim_confirmation, offer_confirmations

    run_dir = tmp_path / "run-1"
    run_dir.mkdir()
    read_end, write_end = os.pipe()  # nobody presses Enter
    out = io.StringIO()
    operator = ConsoleOperator(os.fdopen(read_end), out)
    operator.poll_s = 0.01
    held = []

    def server_then_page():
        while "Press Enter here when done" not in out.getvalue():  # the prompt first, without the page
            threading.Event().wait(0.01)
        held.append(offer_confirmations(tmp_path))
        while "can now also be confirmed" not in out.getvalue():
            threading.Event().wait(0.01)
        claim_confirmation(run_dir, 0, "web", "192.0.2.7")

    threading.Thread(target=server_then_page, daemon=True).start()
    try:
        operator.perform(_step(), ConfirmationDoor(run_dir, 0))
    finally:
        os.close(write_end)
        for fd in held:
            os.close(fd)
    text = out.getvalue()
    assert "Press Enter here when done (" in text and "can now also be confirmed on the run's web page" in text
    assert "Confirmed on the web page from 192.0.2.7" in text


def test_a_confirmation_is_never_read_half_written(tmp_path, monkeypatch):
    import labflux.store.confirm as confirm
    from labflux.store.confirm import claim_confirmation, confirmation_path, read_confirmation

    seen = []
    fdopen = os.fdopen

    def looking_while_it_is_written(fd, *a, **k):  # the console looks just as the page writes
        seen.append(read_confirmation(tmp_path, 3))
        return fdopen(fd, *a, **k)

    monkeypatch.setattr(confirm.os, "fdopen", looking_while_it_is_written)
    assert claim_confirmation(tmp_path, 3, "web", "192.0.2.7")
    monkeypatch.undo()
    assert seen == [None]  # not yet confirmed, never "confirmed by an unknown confirmer"

    assert not claim_confirmation(tmp_path, 3, "console")
    assert read_confirmation(tmp_path, 3)["by"] == "web" and os.stat(confirmation_path(tmp_path, 3)).st_nlink == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["operator-0003.confirmed.json"]  # no temporary left


@pytest.mark.timeout(120)
def test_serve_allow_operator_says_so_to_the_console_while_it_runs(runs):
    from labflux.store.confirm import web_can_confirm

    run_dir = next(runs.iterdir())
    assert not web_can_confirm(run_dir)
    server = Server(runs, "--allow-operator")
    try:
        assert web_can_confirm(run_dir)
    finally:
        server.close()
    assert not web_can_confirm(run_dir)
    plain = Server(runs)
    try:
        assert not web_can_confirm(run_dir)  # read-only: it cannot take the step
    finally:
        plain.close()


# -- the connection guard's bookkeeping, in process (what the real server above relies on) ------
class _Conn:
    """A connection as the server's protocol reports it: closed when the guard says so."""

    def __init__(self, port: int, host: str = "10.0.0.1"):
        self.client, self.closes = (host, port), 0

    def close(self) -> None:
        self.closes += 1


def _open(guard, port: int, host: str = "10.0.0.1") -> tuple[_Conn, bool]:
    conn = _Conn(port, host)
    return conn, guard.opened(conn, conn.client, conn.close)


def test_a_full_server_closes_the_oldest_connection_without_the_token_and_refuses_only_when_all_hold_it():
    from labflux.web.guard import ConnectionGuard

    guard = ConnectionGuard(max_connections=3)
    a, _ = _open(guard, 1)
    b, _ = _open(guard, 2)
    c, _ = _open(guard, 3)
    guard.authenticated(a.client)  # the oldest showed the token: it stays
    d, ok = _open(guard, 4)
    assert ok and (a.closes, b.closes, c.closes) == (0, 1, 0)  # the oldest without the token made room
    assert guard.open_connections() == (3, 1) and guard.counts["evicted"] == 1
    guard.authenticated(c.client)
    guard.authenticated(d.client)
    e, ok = _open(guard, 5)
    assert not ok and e.closes == 0 and guard.counts["refused"] == 1  # every open one holds the token: 503
    assert guard.open_connections() == (3, 3) and (a.closes, c.closes, d.closes) == (0, 0, 0)
    guard.closed(a)  # one leaves: the next one is let in
    f, ok = _open(guard, 6)
    assert ok and guard.open_connections() == (3, 2)
    guard.authenticated(b.client)  # a closed connection's address showing the token later changes nothing
    assert guard.open_connections() == (3, 2)
    with pytest.raises(ValueError):
        ConnectionGuard(max_connections=0)
    with pytest.raises(ValueError):
        ConnectionGuard(max_streams_per_client=0)
    assert ConnectionGuard(max_connections=1, max_streams_per_client=1).max_connections == 1


def test_a_connection_without_the_token_is_closed_at_its_deadline_and_one_with_it_stays():
    from labflux.web.guard import FIRST_REQUEST_S, ConnectionGuard

    guard = ConnectionGuard()
    assert guard.first_request_s == FIRST_REQUEST_S == 5.0
    idle, _ = _open(guard, 1)
    holder, _ = _open(guard, 2)
    guard.authenticated(holder.client)
    guard.authenticated(None)  # a connection with no address: nothing to mark
    guard.expire(idle)
    guard.expire(holder)
    assert (idle.closes, holder.closes) == (1, 0) and guard.counts["expired"] == 1
    assert guard.open_connections() == (1, 1)
    guard.expire(idle)  # already gone: not closed twice
    assert idle.closes == 1 and guard.counts["expired"] == 1
    # the same address and port reused by a new connection: the old one's close leaves it be
    again, _ = _open(guard, 1)
    guard.closed(idle)
    guard.authenticated(again.client)
    assert guard.open_connections() == (2, 2)


def test_live_streams_are_counted_per_address_and_each_given_back_once():
    from labflux.web.guard import MAX_STREAMS_PER_CLIENT, ConnectionGuard

    assert ConnectionGuard().max_streams_per_client == MAX_STREAMS_PER_CLIENT == 16
    guard = ConnectionGuard(max_streams_per_client=2)
    first = guard.stream_opened(("10.0.0.1", 1))
    second = guard.stream_opened(("10.0.0.1", 2))
    assert first is not None and second is not None and guard.streams("10.0.0.1") == 2
    assert guard.stream_opened(("10.0.0.1", 3)) is None and guard.counts["streams_refused"] == 1
    other = guard.stream_opened(("10.0.0.2", 1))  # another address has its own limit
    assert other is not None and guard.streams("10.0.0.2") == 1
    first.release()
    first.release()  # given back once, however often called
    assert guard.streams("10.0.0.1") == 1
    assert guard.stream_opened(("10.0.0.1", 4)) is not None and guard.streams("10.0.0.1") == 2
    other.release()
    assert guard.streams("10.0.0.2") == 0 and "10.0.0.2" not in guard._streams


# -- the token's entropy, the refusals' connection, the body's checks, in process -----------------
def test_a_token_s_entropy_counts_its_alphabet_and_a_patterned_one_its_patterns():
    from labflux.web.auth import new_token, token_entropy_bits

    assert token_entropy_bits("") == 0.0
    assert token_entropy_bits("3f9a0c7be1d45268a9f0b3c71e5d2a84") == pytest.approx(128.0)  # 32 hex digits
    assert token_entropy_bits("3F9A0C7BE1D45268A9F0B3C71E5D2A84") == pytest.approx(128.0)
    letters_digits = "k3x9q2m7w1z8r4t6y0p5vbnhgjusoiaeldcf"  # lower case and digits: 36 symbols
    assert token_entropy_bits(letters_digits) == pytest.approx(36 * math.log2(36))
    assert token_entropy_bits(letters_digits.upper()) == pytest.approx(36 * math.log2(36))
    assert token_entropy_bits(new_token()) > 250  # 43 of 64 symbols: about 258
    # patterned: the Shannon entropy of its characters or of its steps, whichever is less
    assert token_entropy_bits("a" * 40) == 0.0
    h = -(20 / 39) * math.log2(20 / 39) - (19 / 39) * math.log2(19 / 39)  # steps +1 twenty times, -1 nineteen
    assert token_entropy_bits("ab" * 20) == pytest.approx(40 * h)
    assert token_entropy_bits("abc" * 12) == pytest.approx(36 * min(math.log2(3), _h([24, 11])))  # steps +1, +1, -2


def _h(counts) -> float:
    n = sum(counts)
    return -sum(c / n * math.log2(c / n) for c in counts)


@pytest.mark.parametrize("weak", ["a" * 40, "password" * 5, "abcdefghijklmnopqrstuvwxyzABCDEFGHIJ", "0123456789" * 4])
def test_a_weak_token_file_is_refused_naming_its_bits(tmp_path, weak):
    from labflux.errors import UserError
    from labflux.web.auth import load_or_create_token

    path = tmp_path / "token"
    path.write_text(weak + "\n")
    path.chmod(0o600)
    with pytest.raises(UserError, match=r"too easy to guess \(about \d+ bits, 128 needed\)"):
        load_or_create_token(path)


def test_a_refused_request_closes_its_connection_and_a_body_that_is_not_utf8_or_json_is_400(runs):
    run_id = next(runs.iterdir()).name
    url = f"/api/runs/{run_id}/operator"
    with _client(runs, allow_operator=True) as client:
        res = client.get("/api/runs")  # no token: 401, the connection closed, how to sign in said
        assert res.status_code == 401 and res.headers["connection"] == "close"
        assert res.headers["www-authenticate"] == 'Bearer realm="labflux"' and res.headers["x-frame-options"] == "DENY"
        res = client.get(f"/api/runs?token=bad&token={TOKEN}", follow_redirects=False)
        assert res.status_code == 400 and res.headers["connection"] == "close"
        res = client.post(url, headers={**BEARER, "Content-Length": "5000"}, content=b"{}" + b" " * 4998)
        assert res.status_code == 413 and res.headers["connection"] == "close"
        res = client.post(url, headers=BEARER, content=b'{"wait": "\xff\xfe"}')
        assert res.status_code == 400 and res.json()["error"] == "the body is not UTF-8"
        res = client.post(url, headers=BEARER, content=b'{"wait": 0')
        assert res.status_code == 400 and res.json()["error"] == "the body is not JSON"
        # brackets and escaped quotes inside a string are no nesting: the step check answers
        res = client.post(url, headers=BEARER, content=b'{"wait": 0, "x": "\\"' + b"[" * 20 + b'\\\\"}')
        assert res.status_code == 409


def test_a_request_with_the_token_lets_its_connection_stay_when_the_server_is_full(runs):
    from labflux.web.guard import ConnectionGuard

    guard = ConnectionGuard(max_connections=2)
    app = create_app([runs], TOKEN, 8765, False, guard)
    with TestClient(app, base_url="http://127.0.0.1:8765") as client:
        held, idle = _Conn(50000, "testclient"), _Conn(50001, "testclient")
        assert guard.opened(held, held.client, held.close) and guard.opened(idle, idle.client, idle.close)
        assert client.get("/api/runs").status_code == 401 and guard.open_connections() == (2, 0)
        assert client.get("/api/runs", headers=BEARER).status_code == 200  # the test client is port 50000
        assert guard.open_connections() == (2, 1)
        newcomer, _ = _open(guard, 50002)
        assert (held.closes, idle.closes) == (0, 1)  # room made by closing the one without the token
