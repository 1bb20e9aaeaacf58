"""labflux.drivers and labflux.protocols come from labflux's own tree, or are refused.

The repository keeps ``drivers/`` and ``protocols/`` beside ``labflux/``; they install as
``labflux.drivers`` and ``labflux.protocols`` (pyproject's ``[tool.setuptools.package-dir]``). A
wheel puts them inside ``site-packages/labflux/``; an editable install maps them, by name, to the
clone it was made from. Python started in a second clone or a ``git worktree`` with the first
one's environment imports the second tree's ``labflux`` (the working directory or PYTHONPATH comes
first) but the first tree's ``labflux.drivers`` and ``labflux.protocols`` (its editable finder):
a driver changed in the second tree would silently not be what runs. Each of the two packages
calls ``refuse_other_tree`` first thing, so that mix stops at import, in one line.
"""

from __future__ import annotations

import sys
from pathlib import Path

from labflux.errors import UserError


class OtherTreeError(UserError, ImportError):
    """``labflux.drivers`` or ``labflux.protocols`` from another tree than ``labflux``'s own."""


def refuse_other_tree(name: str, init_file: str) -> None:
    """Raise ``OtherTreeError`` unless the package ``name`` (``labflux.drivers``), whose
    ``__init__.py`` is ``init_file``, lies where labflux's own tree has it: beside ``labflux/``
    (a clone: ``drivers/``) or inside it (a wheel: ``site-packages/labflux/drivers/``)."""
    labflux_init = sys.modules["labflux"].__file__
    assert labflux_init is not None  # a regular package, not a namespace
    labflux_dir = Path(labflux_init).resolve().parent
    here = Path(init_file).resolve().parent
    folder = name.rpartition(".")[2]
    if here in (labflux_dir / folder, labflux_dir.parent / folder):
        return
    raise OtherTreeError(
        f"{name} is {here} but labflux is {labflux_dir}: two trees (an editable install of {here.parent} "
        f"used from {labflux_dir.parent}); in {labflux_dir.parent}, use a venv of its own with "
        f"`pip install -e .` there"
    )
