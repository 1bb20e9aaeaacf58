"""``labflux serve``: the run folders in a web browser, live, behind an access token
(``labflux.web``; the ``labflux[web]`` extra)."""

from __future__ import annotations

from labflux.errors import UserError
from labflux.web import (
    serve,  # light: the web stack (Starlette, uvicorn) is loaded, or its absence said, in serve
    users,  # light: the standard library
)
from labflux.web.guard import MAX_CONNECTIONS, MAX_STREAMS_PER_CLIENT  # light: plain numbers


def configure(p) -> None:
    p.description = (
        "Serve the run folders under RUNS_DIR (default runs/) as web pages that update as the runs go on: the "
        "list of runs, and each run as labflux watch shows it, with /api/runs for scripts. Prints one URL with an "
        "access token; without the token every page and API answers 401. People get tokens of their own with roles "
        "(--add-user NAME --role observer|operator|admin): an operator confirms steps and stops a run from its page, "
        "an admin also starts a queued protocol or campaign (RUNS_DIR/queue/*.toml) and resumes. Needs labflux[web]."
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
        help="let a person with the server's own token (the printed URL's) confirm a waiting operator step and "
        "stop a run from its page, as an operator (named users act by their --role)",
    )
    people = p.add_argument_group("people: named tokens with roles (observer, operator, admin)")
    people.add_argument(
        "--users-file",
        metavar="FILE",
        help=f"the named tokens (hashed, mode 0600; default: {users.USERS_FILE_NAME} beside --token-file, "
        f"else in ~/.config/labflux/)",
    )
    people.add_argument(
        "--add-user",
        metavar="NAME",
        help="make a token for NAME with --role, print it once, keep only its hash; then exit",
    )
    people.add_argument(
        "--role",
        help="with --add-user: observer (sees), operator (also confirms steps, stops a run), "
        "admin (also starts a queued protocol or campaign, resumes)",
    )
    people.add_argument("--remove-user", metavar="NAME", help="remove NAME's token; then exit")
    people.add_argument(
        "--list-users", action="store_true", help="the users' names and roles (never a token); then exit"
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
    users_file = args.users_file or users.default_users_file(args.token_file)
    if args.add_user is not None or args.remove_user is not None or args.list_users:
        return _manage_users(args, users_file)
    if args.role is not None:
        raise UserError("--role goes with --add-user NAME")
    from labflux.backends.hardware_config import GeneratorConfig  # a stop's off over a hardware run's port

    return serve(
        args.run_dirs or ["runs"],
        host=args.host,
        port=args.port,
        token_file=args.token_file,
        allow_operator=args.allow_operator,
        max_connections=args.max_connections,
        max_streams_per_client=args.max_streams_per_client,
        users_file=users_file,
        generator_model=GeneratorConfig,
    )


def _manage_users(args, users_file) -> int:
    if sum((args.add_user is not None, args.remove_user is not None, bool(args.list_users))) > 1:
        raise UserError("one of --add-user, --remove-user, --list-users at a time")
    if args.add_user is not None:
        if args.role is None:
            raise UserError(f"--add-user {args.add_user}: give its --role ({', '.join(users.ROLES)})")
        users.check_role(args.role)
        token = users.add_user(users_file, args.add_user, args.role)
        print(f"labflux serve: {args.add_user} ({args.role}) added to {users_file}. Their token, shown this once:")
        print(f"    {token}")
        print("Open the server's address with ?token=THAT_TOKEN (the server's own URL, its token replaced).")
        return 0
    if args.role is not None:
        raise UserError("--role goes with --add-user NAME")
    if args.remove_user is not None:
        users.remove_user(users_file, args.remove_user)
        print(f"labflux serve: {args.remove_user} removed from {users_file}; their token opens nothing now")
        return 0
    listed = users.list_users(users_file)
    if not listed:
        print(f"labflux serve: no users in {users_file}")
    for name, role in listed:
        print(f"{name}\t{role}")
    return 0
