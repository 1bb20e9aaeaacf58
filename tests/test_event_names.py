"""The journal's event names are spelled once, in ``labflux.store.records`` (``Event``, and the
``step_done`` kinds ``StepKind``): a module of labflux/ or drivers/ that spells one as a bare
string fails here.

The scan reads each module's syntax tree. An unambiguous name (``step_done``, ``rewound``,
``operator_waiting`` ...) is caught as any string constant. The names that are ordinary words
too (``started``, ``resumed``, ``finished``, ``failed``, ``interrupted``, ``file``, ``log``: a
manifest's ``status`` is ``failed`` or ``interrupted``, an axis is on a ``log`` scale) are caught
only where they are used as event names: compared with an event (``ev["event"]``,
``ev.get("event")``, or a name assigned from one), in a tuple, list or set of event names (one
holding an unambiguous name, or compared with an event, or assigned to a name with ``EVENT`` in
it), as the event of a journal call (``store.journal("log", ...)``, or a name it is given
and what that name is assigned: ``status = "interrupted" if ... else "failed"``), as the value of an
``"event"`` key or an ``event=`` argument or parameter default. A ``StepKind`` value (``acquire``,
``skipped``) is caught where it is compared with a record's ``kind`` or given as one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from conftest import ROOT
from labflux.store.records import Event, StepKind

#: the names that are ordinary words too: caught only where used as event names
AMBIGUOUS = frozenset({"started", "resumed", "finished", "failed", "interrupted", "file", "log"})
EVENT_NAMES = frozenset(e.value for e in Event)
UNAMBIGUOUS = EVENT_NAMES - AMBIGUOUS
KINDS = frozenset(k.value for k in StepKind)
assert AMBIGUOUS <= EVENT_NAMES

#: where the names are declared
DECLARED = "labflux/store/records.py"
#: The run loop, being rewritten onto ``labflux.store.records`` (its journal writers and resume
#: still spell the names): each file leaves this list as its rewrite lands; a file listed here
#: that spells none any more fails ``test_the_pending_list_holds_only_files_that_still_spell_names``.
PENDING_REWRITE: frozenset[str] = frozenset()


def _const(node) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _is_key_access(node, key: str, names: set[str] = frozenset()) -> bool:
    """``x["key"]``, ``x.get("key"[, default])``, or a name assigned from one of them."""
    if isinstance(node, ast.Subscript):
        return _const(node.slice) == key
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" and node.args:
        return _const(node.args[0]) == key
    return isinstance(node, ast.Name) and node.id in names


def _is_journal_call(node) -> bool:
    """``store.journal(EVENT, **fields)`` (or the store's ``_write_journal``)."""
    if not isinstance(node, ast.Call):
        return False
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    return name in ("journal", "_write_journal")


def _strings_of(node) -> list[ast.Constant]:
    """The string constants an expression is made of: itself, a collection's elements, the
    branches of ``a if c else b``."""
    if _const(node) is not None:
        return [node]
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return [c for elt in node.elts for c in _strings_of(elt)]
    if isinstance(node, ast.IfExp):
        return _strings_of(node.body) + _strings_of(node.orelse)
    return []


def _assigned_from(tree, key: str) -> set[str]:
    """Names assigned ``x["key"]`` or ``x.get("key")`` anywhere in the module (``name = e.get("event")``,
    ``name, kind = e.get("event"), e.get("kind")``): flow-insensitive, which is enough here."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Assign, ast.AnnAssign, ast.NamedExpr)):
            continue
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        for target in targets:
            pairs = ([(target, node.value)] if not isinstance(target, ast.Tuple)
                     else list(zip(target.elts, node.value.elts)) if isinstance(node.value, ast.Tuple) else [])
            names |= {t.id for t, v in pairs if isinstance(t, ast.Name) and _is_key_access(v, key)}
    return names


def spelled_names(source: str) -> list[tuple[int, str]]:
    """(line, name) of each event name (or step kind) ``source`` spells as a bare string."""
    tree = ast.parse(source)
    found: dict[tuple[int, int], tuple[int, str]] = {}
    event_vars = _assigned_from(tree, "event")
    kind_vars = _assigned_from(tree, "kind")
    journaled = {node.args[0].id for node in ast.walk(tree)  # names journaled as the event: what they are given
                 if _is_journal_call(node) and node.args and isinstance(node.args[0], ast.Name)}

    def flag(nodes, names=EVENT_NAMES) -> None:
        for c in nodes:
            if c.value in names:
                found[(c.lineno, c.col_offset)] = (c.lineno, c.value)

    for node in ast.walk(tree):
        if _const(node) in UNAMBIGUOUS:
            flag([node])
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            for key, vars_, names in (("event", event_vars, EVENT_NAMES), ("kind", kind_vars, KINDS)):
                if any(_is_key_access(s, key, vars_) for s in sides):
                    flag([c for s in sides for c in _strings_of(s)], names)
        elif isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            strings = _strings_of(node)
            if any(c.value in UNAMBIGUOUS for c in strings):
                flag(strings)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if node.value is not None and any(isinstance(t, ast.Name) and ("EVENT" in t.id.upper() or t.id in journaled)
                                              for t in targets):
                flag(_strings_of(node.value))
        elif isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if k is not None and _const(k) == "event":
                    flag(_strings_of(v))
                elif k is not None and _const(k) == "kind":
                    flag(_strings_of(v), KINDS)
        elif isinstance(node, ast.Call):
            if _is_journal_call(node) and node.args:
                flag(_strings_of(node.args[0]))
                for kw in node.keywords:
                    if kw.arg == "kind":
                        flag(_strings_of(kw.value), KINDS)
            for kw in node.keywords:
                if kw.arg == "event":
                    flag(_strings_of(kw.value))
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            positional = [*args.posonlyargs, *args.args]
            defaults = list(zip(positional[len(positional) - len(args.defaults):], args.defaults))
            defaults += [(a, d) for a, d in zip(args.kwonlyargs, args.kw_defaults) if d is not None]
            flag([c for a, d in defaults if a.arg == "event" for c in _strings_of(d)])
    return sorted(found.values())


def _modules() -> list[Path]:
    return sorted(p for folder in ("labflux", "drivers") for p in (ROOT / folder).rglob("*.py"))


def _spelled_by_module() -> dict[str, list[tuple[int, str]]]:
    out = {}
    for path in _modules():
        rel = path.relative_to(ROOT).as_posix()
        if rel != DECLARED:
            spelled = spelled_names(path.read_text(encoding="utf-8"))
            if spelled:
                out[rel] = spelled
    return out


def test_no_module_spells_an_event_name_as_a_bare_string():
    stray = {rel: spelled for rel, spelled in _spelled_by_module().items() if rel not in PENDING_REWRITE}
    assert stray == {}, "use labflux.store.records.Event (or StepKind): " + "; ".join(
        f"{rel}: " + ", ".join(f"line {n} {name!r}" for n, name in spelled) for rel, spelled in stray.items())


def test_the_pending_list_holds_only_files_that_still_spell_names():
    spelled = _spelled_by_module()
    done = sorted(rel for rel in PENDING_REWRITE if rel not in spelled)
    assert done == [], f"these spell no event name any more: take them off PENDING_REWRITE: {done}"
    assert all((ROOT / rel).is_file() for rel in PENDING_REWRITE)


PLANTED = '''
def replay(events, store, manifest, ax, e, record):
    done = [ev for ev in events if ev["event"] == "step_done"]
    begun = [ev for ev in events if ev.get("event") in ("started", "resumed")]
    name, kind = e.get("event"), e.get("kind")
    if name == "finished" or kind == "acquire":
        pass
    store.journal("log", level="warning", message="the word log")
    store.journal("step_done" if record else "failed", step=1, kind="skipped")
    END_EVENTS = ("finished", "interrupted", "failed")
    line = {"event": "file", "path": "data/p000_r00.csv", "kind": "acquire"}
    waiting = {"operator_waiting": True}
    acquire(event="repeat_redone")
    if e["event"] != "world_refused":
        pass
    how = "interrupted" if record else "failed"
    store.journal(how, reason="Ctrl-C")


def acquire(i, step, event="step_done"):
    pass


def ordinary(manifest, ax, interrupted, state, row):
    manifest["status"] = "failed"
    status = "interrupted" if interrupted else "failed"
    if state.get("status") in ("failed", "interrupted", "finished"):
        pass
    ax.set_xscale("log")
    kind = "file"
    text = f"the run finished: {row} started, file written"
    words = ("started", "finished")
    if row["kind"] == "refill" or kind == "prepare":
        pass
    return "log", "file", "started"
'''


def test_the_scan_catches_a_planted_event_name_and_leaves_ordinary_words_alone():
    assert spelled_names(PLANTED) == [
        (3, "step_done"),
        (4, "resumed"), (4, "started"),
        (6, "acquire"), (6, "finished"),
        (8, "log"),
        (9, "failed"), (9, "skipped"), (9, "step_done"),
        (10, "failed"), (10, "finished"), (10, "interrupted"),
        (11, "acquire"), (11, "file"),
        (12, "operator_waiting"),
        (13, "repeat_redone"),
        (14, "world_refused"),
        (16, "failed"), (16, "interrupted"),
        (20, "step_done"),
    ]


@pytest.mark.parametrize("planted", [
    'x = ev["event"] == "rewound"',
    'x = "designed"',
    'x = e.get("event", None) not in {"file", "log"}',
    'store.journal("interrupted", sync=True, reason="Ctrl-C")',
    'x = dict(event="world_checked")',
])
def test_a_planted_violation_in_a_module_fails_the_scan(planted):
    assert spelled_names(planted), planted
    assert spelled_names(planted.replace('"', "'")), planted  # the quotes do not matter
