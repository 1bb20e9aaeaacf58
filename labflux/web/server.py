"""Running the app under uvicorn: bind the address (a port in use is one line), print the URL
with its token, as a notebook server does, and serve until Ctrl-C (or SIGTERM)."""

from __future__ import annotations

import socket
import sys

import uvicorn

from labflux.errors import UserError
from labflux.store.confirm import announce_server, withdraw_server
from labflux.web.app import create_app
from labflux.web.auth import load_or_create_token, new_token

#: Hosts that mean "every address of this machine": the URL names the machine instead.
ANY_HOST = ("0.0.0.0", "::", "")


def bind(host: str, port: int) -> socket.socket:
    if not 0 <= port <= 65535:
        raise UserError(f"--port {port}: must be 0-65535")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise UserError(f"--host {host}: {exc.strerror}") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def url_for(host: str, port: int, token: str) -> str:
    name = socket.gethostname() if host in ANY_HOST else host
    if ":" in name:
        name = f"[{name}]"
    return f"http://{name}:{port}/?token={token}"


def serve(run_dirs, host: str = "127.0.0.1", port: int = 8765, token_file=None, allow_operator: bool = False) -> int:
    token = load_or_create_token(token_file) if token_file else new_token()
    run_dirs = [str(d) for d in (run_dirs or ["runs"])]
    sock = bind(host, port)
    bound_port = sock.getsockname()[1]  # --port 0: the one the system chose
    try:
        app = create_app(run_dirs, token, bound_port, allow_operator)  # a missing folder stops here (exit 2)
    except BaseException:
        sock.close()
        raise
    # a run's console prompt offers this page only while a server that confirms serves its folder
    # (announced before the URL is printed; a notice left by a process that died is ignored)
    notice = announce_server(run_dirs, allow_operator, url_for(host, bound_port, "").removesuffix("?token="))
    what = "operator steps can be confirmed from a run's page" if allow_operator else "read-only"
    print(f"labflux serve: the runs under {', '.join(run_dirs)} ({what}); Ctrl-C stops serving. Open:", flush=True)
    print(f"    {url_for(host, bound_port, token)}", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(
            "labflux serve: listening beyond this machine; anyone with the URL (its token) sees the runs",
            file=sys.stderr,
            flush=True,
        )
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", timeout_graceful_shutdown=1)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        withdraw_server(notice)
        sock.close()
    return 0
