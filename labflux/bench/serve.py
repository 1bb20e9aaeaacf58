"""``labflux bench serve``: a token holder's API latency while ``labflux serve`` is pressed.

It makes one simulated run (quickstart, one repeat a point), copies it to ``--runs`` run
folders, starts ``labflux serve`` on them as a user would, and times ``GET /api/runs`` (a new
connection each call, as a script makes): alone; with ``--idle`` connections open that never
send a byte (no token); and with ``--streams`` list pages open (``/api/stream``, each from its
own loopback address, as that many browsers; ``--nofile N``: the server under an open-file
limit of N, as many systems start a process), reporting the median of ``--calls`` calls, the
slowest, the server's CPU (% of a core) and what the server did with the idle connections.
"""

from __future__ import annotations

import os
import selectors
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: How long one timed call may take at most [s] (a backstop: it is reported as such).
CALL_TIMEOUT_S = 30.0


def _serve(runs: Path, nofile: int | None) -> tuple[subprocess.Popen, str, int, str]:
    def limit_files():  # the server's open-file limit, soft and hard, as a stock system sets it
        if nofile is not None:
            import resource

            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    proc = subprocess.Popen(
        [sys.executable, "-m", "labflux.cli", "serve", "--port", "0", str(runs)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit_files,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "?token=" in line:
            url = line.strip()
            break
    else:
        raise SystemExit(f"labflux serve printed no URL: {proc.stderr.read() if proc.stderr else ''}")
    base, _, token = url.partition("/?token=")
    host, _, port = base.removeprefix("http://").rpartition(":")
    threading.Thread(target=lambda: [None for _ in proc.stdout or ()], daemon=True).start()
    return proc, host.strip("[]"), int(port), token


def _call(host: str, port: int, token: str, path: str = "/api/runs") -> float:
    """One GET on a new connection, read to its end; its time [s] (``inf`` past the backstop)."""
    t0 = time.perf_counter()
    try:
        with socket.create_connection((host, port), timeout=CALL_TIMEOUT_S) as s:
            s.sendall(
                f"GET {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\nConnection: close\r\n\r\n".encode()
            )
            head = b""
            while chunk := s.recv(65536):
                head += chunk
        if not head.startswith(b"HTTP/1.1 200"):
            return float("inf")
    except OSError:
        return float("inf")
    return time.perf_counter() - t0


def _cpu_s(pid: int) -> float:
    """The process's user + system CPU time [s] (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _timed(host, port, token, calls: int, pid: int, then=None) -> dict:
    """``calls`` timed calls, ``then()`` (what to look at right after them), and the server's CPU
    over the calls and a few seconds beside them."""
    cpu0, t0 = _cpu_s(pid), time.perf_counter()
    times = [_call(host, port, token) for _ in range(calls)]
    seen = then() if then is not None else ""
    settle_s = 5.0  # the server's own load beside the calls
    time.sleep(settle_s)
    cpu = (_cpu_s(pid) - cpu0) / (time.perf_counter() - t0)
    failed = sum(t == float("inf") for t in times)
    return {"median_s": statistics.median(times), "max_s": max(times), "cpu_pct": 100 * cpu, "seen": seen,
            "failed": failed}  # fmt: skip


def _ms(t_s: float) -> str:
    return f"{1e3 * t_s:8.1f} ms" if t_s != float("inf") else "  failed   "


def _closed(socks: list[socket.socket]) -> int:
    """How many of ``socks`` the server has closed (or reset)."""
    closed = 0
    for s in socks:
        s.setblocking(False)
        try:
            closed += s.recv(1) == b""
        except BlockingIOError:
            pass
        except OSError:
            closed += 1
    return closed


def _raise_files(n: int) -> None:
    try:
        import resource
    except ImportError:
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = n + 256
    if soft != resource.RLIM_INFINITY and soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want if hard == resource.RLIM_INFINITY else min(want, hard), hard))


def _streams(host: str, port: int, token: str, n: int) -> tuple[list[socket.socket], threading.Event]:
    """``n`` list pages: each a connection from its own loopback address (127.0.1.x, where the
    system lets one bind it) reading ``/api/stream``; a thread reads them all, discarding."""
    socks = []
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind((f"127.0.{1 + i // 250}.{1 + i % 250}", 0))
        except OSError:
            pass
        s.settimeout(CALL_TIMEOUT_S)
        s.connect((host, port))
        s.sendall(f"GET /api/stream HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {token}\r\n\r\n".encode())
        s.setblocking(False)
        socks.append(s)
    stop = threading.Event()

    def read():
        sel = selectors.DefaultSelector()
        for s in socks:
            sel.register(s, selectors.EVENT_READ)
        while not stop.is_set():
            for key, _ in sel.select(0.2):
                try:
                    if not key.fileobj.recv(1 << 20):  # type: ignore[union-attr]
                        sel.unregister(key.fileobj)
                except OSError:
                    sel.unregister(key.fileobj)

    threading.Thread(target=read, daemon=True).start()
    return socks, stop


def serve_bench(args) -> int:
    _raise_files(args.idle + args.streams)
    with tempfile.TemporaryDirectory(prefix="labflux-bench-serve-") as tmp:
        base = Path(tmp) / "made"
        res = subprocess.run(
            [sys.executable, "-m", "labflux.cli", "run", "quickstart", "--out", str(base), "--quiet",
             "--repeats", "1", "--acquisition-s", "10"],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        if res.returncode != 0:
            print(f"labflux bench serve: the run to copy failed: {res.stderr.strip()}", file=sys.stderr)
            return 1
        (made,) = [p for p in base.iterdir() if p.is_dir()]
        runs = Path(tmp) / "runs"
        runs.mkdir()
        for i in range(args.runs):
            shutil.copytree(made, runs / f"{made.name}-{i:04d}")
        proc, host, port, token = _serve(runs, args.nofile)
        try:
            _call(host, port, token)  # the server reads every run once
            rows = [("alone", _timed(host, port, token, args.calls, proc.pid))]

            idle = []
            for _ in range(args.idle):
                try:
                    idle.append(socket.create_connection((host, port), timeout=CALL_TIMEOUT_S))
                except OSError:
                    break
            figures = _timed(
                host, port, token, args.calls, proc.pid,
                then=lambda: f"{_closed(idle)} of them closed by the server right after the calls",
            )  # fmt: skip
            figures["seen"] += f", {_closed(idle)} a few seconds later"
            for s in idle:
                s.close()
            rows.append((f"{len(idle)} idle connections (no token)", figures))

            socks, stop = _streams(host, port, token, args.streams)
            time.sleep(2.0)  # every page has its first event
            rows.append((f"{args.streams} open list streams", _timed(host, port, token, args.calls, proc.pid)))
            stop.set()
            for s in socks:
                s.close()
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        err = proc.stderr.read() if proc.stderr else ""
    print(
        f"labflux bench serve: GET /api/runs over {args.runs} runs, a new connection each call, median of {args.calls}"
    )
    for name, f in rows:
        failed = (
            f"   {f['failed']} of {args.calls} calls failed or passed {CALL_TIMEOUT_S:.0f} s" if f["failed"] else ""
        )
        print(
            f"  {name:36s} median {_ms(f['median_s'])}   max {_ms(f['max_s'])}   "
            f"server CPU {f['cpu_pct']:5.1f} % of a core{failed}"
        )
        if f["seen"]:
            print(f"  {'':36s} ({f['seen']})")
    print(
        f"  the server's stderr: {len(err.splitlines())} lines{', a traceback among them' if 'Traceback' in err else ''}"
    )
    return 0
