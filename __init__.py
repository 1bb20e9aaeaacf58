"""The clone's own folder, not a module of labflux: it stands for the package it holds.

Python started in the folder that holds a clone named ``labflux`` (``cd ..; python``) finds this
folder first under the name ``labflux``. Without this file that was an empty namespace package
(``AttributeError: module 'labflux' has no attribute 'run'``), whatever was installed. Imported
so, this file becomes ``labflux/__init__.py`` of the clone: its ``__path__`` is ``labflux/``, then
the clone itself (so ``labflux.drivers`` and ``labflux.protocols`` are its ``drivers/`` and
``protocols/``, as an editable install maps them), and the package's own ``__init__`` runs here.
Under any other name (a tool walking the tree) it does nothing. Never installed (pyproject lists
the packages by name).
"""

import os as _os

_clone = _os.path.dirname(_os.path.abspath(__file__))
_package_init = _os.path.join(_clone, "labflux", "__init__.py")
if __name__ == "labflux" and _os.path.isfile(_package_init):
    __path__ = [_os.path.dirname(_package_init), _clone]
    __file__ = _package_init
    if __spec__ is not None:  # what importlib and tools read: the package's own file and folders
        __spec__.origin = _package_init
        __spec__.submodule_search_locations = list(__path__)
    with open(_package_init, encoding="utf-8") as _source:
        _code = compile(_source.read(), _package_init, "exec")
    del _source
    exec(_code)  # the package's __init__, in this module's namespace: labflux as imported anywhere
    del _code
del _os, _clone, _package_init
