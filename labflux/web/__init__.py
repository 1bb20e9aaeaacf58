"""``labflux serve``: the run folders and campaigns in a web browser, live (a token guards every
request; what a token may do beyond seeing is its role's). ``catalog`` finds runs and files
safely, ``views`` turns watch's frames into JSON, ``auth`` keeps the token, ``users`` the named
tokens and their roles, ``actions`` what a person does (stop, start, resume: journaled),
``campaigns`` the campaign folders and their timetables, ``gate`` checks the token on every
request and bounds bodies, ``guard`` bounds connections and streams, ``feeds`` shares each live
stream among its clients, ``app`` is the Starlette app, ``server`` runs it under uvicorn.

Starlette and uvicorn come with the optional extra ``labflux[web]``.
"""

from labflux.errors import UserError

#: The one line said when the extra is missing.
MISSING_EXTRA = "labflux serve needs the web extra: pip install 'labflux[web]'"


def serve(
    run_dirs,
    host: str = "127.0.0.1",
    port: int = 8765,
    token_file=None,
    allow_operator: bool = False,
    max_connections: int | None = None,
    max_streams_per_client: int | None = None,
    users_file=None,
    generator_model=None,
) -> int:
    """Serve the runs under ``run_dirs`` until Ctrl-C; prints the URL with its token."""
    try:
        import starlette  # noqa: F401 - the optional web stack (labflux[web]): is it installed?
        import uvicorn  # noqa: F401 - as starlette
    except ImportError:
        raise UserError(MISSING_EXTRA) from None
    from labflux.web.server import serve as _serve  # the web stack: only once it is known to be there

    return _serve(
        run_dirs,
        host=host,
        port=port,
        token_file=token_file,
        allow_operator=allow_operator,
        max_connections=max_connections,
        max_streams_per_client=max_streams_per_client,
        users_file=users_file,
        generator_model=generator_model,
    )
