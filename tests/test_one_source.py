"""Facts stated once and read elsewhere: the backends' names (the registry, each backend, the
``--backend`` choices), the sweep kinds (the sweep classes' literals, the error locations
hidden from people, the README), the fields a run may override (the protocol, ``labflux run``'s
options). The README's layout table against pyproject's layers is in test_import_contracts."""

import argparse
import importlib
import inspect
import typing

import labflux.api
from conftest import ROOT
from labflux.backends import BACKENDS
from labflux.cli import build_parser
from labflux.cli.run import OVERRIDE_OPTIONS
from labflux.protocol.spec import SWEEP_KINDS, ProtocolSpec, Sweep


def _run_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser(["run", "x"])._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["run"]


def _option(parser, flag):
    return next(a for a in parser._actions if flag in a.option_strings)


def test_a_backend_is_named_once():
    for name, ref in BACKENDS.items():
        module, cls = ref.split(":")
        assert getattr(importlib.import_module(module), cls).name == name
    assert _option(_run_parser(), "--backend").choices == list(BACKENDS)


def test_the_sweep_kinds_are_the_sweep_classes_literals():
    classes = typing.get_args(typing.get_args(Sweep)[0])
    assert SWEEP_KINDS == tuple(typing.get_args(c.model_fields["kind"].annotation)[0] for c in classes)
    assert ProtocolSpec.loc_tags == frozenset(SWEEP_KINDS)
    guide = (ROOT / "docs" / "user-guide.md").read_text()
    protocol_files = guide[guide.index("## Protocol files"):guide.index("## The safety envelope")]
    assert [k for k in SWEEP_KINDS if f'"{k}"' not in protocol_files] == []  # each one documented


def test_the_fields_a_run_overrides_are_labflux_runs_options():
    parser = _run_parser()
    assert list(OVERRIDE_OPTIONS) == list(ProtocolSpec.overridable)
    for name, flag in OVERRIDE_OPTIONS.items():
        action = _option(parser, flag)
        assert action.dest == name and action.type is ProtocolSpec.model_fields[name].annotation
    params = inspect.signature(labflux.api.run).parameters  # the API: seed by name, the others as **overrides
    assert any(p.kind is p.VAR_KEYWORD for p in params.values()) and "seed" in ProtocolSpec.overridable
