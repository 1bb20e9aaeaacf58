"""``labflux serve``: the run folders in a web browser, live, behind an access token
(``labflux.web``; the ``labflux[web]`` extra)."""

from __future__ import annotations

from labflux.web import serve  # light: the web stack (Starlette, uvicorn) is loaded, or its absence said, in serve
from labflux.web.guard import MAX_CONNECTIONS, MAX_STREAMS_PER_CLIENT  # light: plain numbers


def configure(p) -> None:
    p.description = (
        "Serve the run folders under RUNS_DIR (default runs/) as web pages that update as the runs go on: the "
        "list of runs, and each run as labflux watch shows it, with /api/runs for scripts. Prints one URL with an "
        "access token; without the token every page and API answers 401. Needs labflux[web]."
    )
    p.add_argument("run_dirs", nargs="*", metavar="RUNS_DIR", help="folders holding run folders (default: runs)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0: the lab network)"
    )
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free one)")
    p.add_argument(
        "--token-file",
        metavar="FILE",
        help="keep the access token in FILE (mode 0600), made there when missing, instead of a new one each start",
    )
    p.add_argument(
        "--allow-operator",
        action="store_true",
        help="let a person with the token confirm a waiting operator step from the run's page",
    )
    p.add_argument(
        "--max-connections",
        type=int,
        metavar="N",
        help=f"connections open at once (default {MAX_CONNECTIONS}); when full, the oldest without the token is closed",
    )
    p.add_argument(
        "--max-streams-per-client",
        type=int,
        metavar="N",
        help=f"live pages one client address may hold open at once (default {MAX_STREAMS_PER_CLIENT})",
    )
    p.set_defaults(func=serve_command)


def serve_command(args) -> int:
    return serve(
        args.run_dirs or ["runs"],
        host=args.host,
        port=args.port,
        token_file=args.token_file,
        allow_operator=args.allow_operator,
        max_connections=args.max_connections,
        max_streams_per_client=args.max_streams_per_client,
    )
