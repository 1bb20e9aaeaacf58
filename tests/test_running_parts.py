"""The run loop's parts, each on its own with its collaborators faked: the heartbeat (a stop
asked from another process), the redo policy (``RecoveringAcquisition``: faults and hard gates,
by backend), the journal's replay (``Resume``) and the executor's command table. The whole run
is tested through ``labflux run`` elsewhere; these say what each part decides."""

from __future__ import annotations

import types

import pytest

from labflux.errors import LinkLost, RigFault, SensorFault, UserError
from labflux.hal import OperatorStep, Recovery
from labflux.protocol.plan import AcquireStep
from labflux.running.bed import BedDepth
from labflux.running.heartbeat import Heartbeat
from labflux.running.quality import QualityFault
from labflux.running.recovery import RecoveringAcquisition
from labflux.running.resume import Resume
from labflux.running.state import RunState
from labflux.safety.stop_request import StopRequested
from labflux.store.records import Event, RepeatRecord


class FakeClock:
    def __init__(self):
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s


class FakeStore:
    """The journal as a list of (event, fields); ``events()`` as the store reads them back."""

    def __init__(self, events=None):
        self.journaled: list[tuple[str, dict]] = []
        self._events = list(events or [])
        self.committed: list[str] = []
        self.journal_path = "journal.jsonl"
        self.run_dir = "run"

    def journal(self, event, sync=False, **fields):
        self.journaled.append((event, fields))

    def events(self):
        return self._events

    def commit_prepared(self, stem):
        self.committed.append(stem)
        return False


class FakeWatchdog:
    def __init__(self):
        self.said: list[tuple[str, str]] = []

    def beat(self, phase):
        self.said.append(("beat", phase))

    def pause(self, phase):
        self.said.append(("pause", phase))


def _rig(backend="hardware", recover=None):
    rig = types.SimpleNamespace(backend=backend, clock=FakeClock(), description={}, restored=None)
    rig.recover = recover or (lambda fault, attempt: Recovery(Recovery.STOP, "no policy"))
    rig.restore = lambda snapshot: setattr(rig, "restored", snapshot)
    return rig


def _state(rig) -> RunState:
    return RunState(bed=BedDepth(rig, 0.152))


def _record(step, point, repeat, **kw) -> RepeatRecord:
    return RepeatRecord(
        step=step,
        point=point,
        repeat=repeat,
        flux_kg_s=kw.pop("flux_kg_s", 5e-3),
        file=f"p{point:03d}_r{repeat:02d}",
        **kw,
    )


# -- the heartbeat --------------------------------------------------------------------------------


def test_a_stop_asked_from_another_process_raises_at_the_next_stoppable_beat_and_once_only():
    watchdog = FakeWatchdog()
    heart = Heartbeat(watchdog)
    heart.beat("settling")  # nothing asked: a beat only
    heart.request_stop({"from_pid": 4242, "reason": "labflux stop"})
    heart.beat("stopping the shaker", stoppable=False)  # the shutdown's own beats never raise
    with pytest.raises(StopRequested, match="4242"):
        heart.beat("acquiring")
    heart.beat("shutting down")  # raised once: the shutdown that follows is not interrupted again
    heart.pause("waiting for the operator")
    assert watchdog.said == [
        ("beat", "settling"),
        ("beat", "stopping the shaker"),
        ("beat", "acquiring"),
        ("beat", "shutting down"),
        ("pause", "waiting for the operator"),
    ]


def test_a_heartbeat_without_a_watchdog_still_honours_a_stop():
    heart = Heartbeat(None)
    heart.request_stop({"from_pid": 7})
    with pytest.raises(StopRequested):
        heart.stop_if_asked()


# -- the redo policy ------------------------------------------------------------------------------


class FakeAcquisition:
    """Raises the given faults in turn, then records the repeat as done."""

    def __init__(self, state, *faults):
        self.state, self.faults, self.calls = state, list(faults), 0

    def acquire(self, i, step, event=Event.STEP_DONE):
        self.calls += 1
        if self.faults:
            raise self.faults.pop(0)
        rec = _record(i, step.point, step.repeat)
        self.state.repeats[rec.key] = rec
        return rec


class FakeOperator:
    def __init__(self):
        self.performed: list[OperatorStep] = []
        self.topped_up = 0

    def top_up(self, i, step):
        self.topped_up += 1

    def perform(self, i, step):
        self.performed.append(step)


def _recovering(backend, *faults, recover=None):
    rig = _rig(backend, recover)
    state = _state(rig)
    store = FakeStore()
    operator = FakeOperator()
    acquisition = FakeAcquisition(state, *faults)
    plan = types.SimpleNamespace(points=[types.SimpleNamespace(setup=None)] * 3)
    progress = types.SimpleNamespace(note=lambda text: None, step_finished=lambda record: None)
    part = RecoveringAcquisition(acquisition, operator, plan, rig, store, state, progress, Heartbeat(None))
    return part, acquisition, operator, store, state


def _gate_fault():
    finding = types.SimpleNamespace(gate="flow", hard=True, text="no flow")
    return QualityFault("point 0: no flow", (finding,))


def test_a_lost_link_the_rig_recovers_from_is_journaled_and_the_repeat_redone():
    part, acquisition, operator, store, state = _recovering(
        "hardware", LinkLost("balance: no answer"), recover=lambda f, n: Recovery(Recovery.REDO, "reconnected", "off")
    )
    part(3, AcquireStep(1, 0))
    assert acquisition.calls == 2 and (1, 0) in state.repeats
    ((event, fields),) = store.journaled
    assert event == Event.REPEAT_ABANDONED
    assert fields["attempt"] == 1 and fields["recovery"] == "redo" and fields["shaker_state"] == "off"
    assert "gates" not in fields and fields["fault"] == "LinkLost: balance: no answer"
    assert operator.topped_up == 2  # before each attempt


def test_a_failed_sensor_skips_the_rest_of_its_point_when_the_policy_says_so():
    part, acquisition, _, store, state = _recovering(
        "hardware", SensorFault("sensor b"), recover=lambda f, n: Recovery(Recovery.SKIP_POINT, "sensor b failed")
    )
    part(3, AcquireStep(1, 0))
    part(4, AcquireStep(1, 1))  # the point's next repeat: skipped without an attempt
    assert acquisition.calls == 1 and not state.repeats
    assert [e for e, _ in store.journaled] == [Event.REPEAT_ABANDONED, Event.STEP_DONE, Event.STEP_DONE]
    assert [f.get("kind") for _, f in store.journaled[1:]] == ["skipped", "skipped"]
    assert store.journaled[2][1]["repeat"] == 1 and store.journaled[2][1]["reason"] == "sensor b failed"


def test_a_fault_the_rig_cannot_recover_from_stops_the_run_with_what_recovery_found():
    part, _, _, store, _ = _recovering(
        "hardware", LinkLost("generator"), recover=lambda f, n: Recovery(Recovery.STOP, "gave up after 3 tries")
    )
    with pytest.raises(LinkLost, match="gave up after 3 tries"):
        part(0, AcquireStep(0, 0))
    assert store.journaled[0][1]["recovery"] == "stop"


def test_a_hard_gate_on_hardware_has_the_operator_look_then_redoes_once_then_stops():
    part, acquisition, operator, store, state = _recovering("hardware", _gate_fault())
    part(2, AcquireStep(0, 1))  # first failure: inspect, redo
    assert acquisition.calls == 2 and (0, 1) in state.repeats
    assert [s.kind for s in operator.performed] == ["inspect"] and "no flow" in operator.performed[0].message
    assert store.journaled[0][1]["recovery"] == "inspect_redo" and store.journaled[0][1]["gates"] == ["flow"]

    acquisition.faults = [_gate_fault()]  # the same repeat fails again (a resumed redo): the run stops
    with pytest.raises(QualityFault, match="failed again"):
        part(2, AcquireStep(0, 1))
    assert store.journaled[-1][1]["recovery"] == "stop"


def test_a_hard_gate_on_the_simulated_rig_stops_at_once():
    part, acquisition, operator, store, _ = _recovering("sim", _gate_fault())
    with pytest.raises(QualityFault, match="bug or an injected fault"):
        part(0, AcquireStep(0, 0))
    assert acquisition.calls == 1 and not operator.performed
    assert isinstance(QualityFault("x"), RigFault)  # exit 3, resumable, as any fault


# -- the journal's replay -------------------------------------------------------------------------


def _replay(events, backend="sim"):
    rig = _rig(backend)
    state = _state(rig)
    protocol = types.SimpleNamespace(acquisition_s=120.0, settle=types.SimpleNamespace(hold_s=1.0))
    plan = types.SimpleNamespace(protocol=protocol, replay=lambda ev: None)
    resume = Resume(plan, rig, FakeStore(events), state, progress=None)
    return resume, state, rig


def _done(step, point, repeat, **kw):
    return {"event": "step_done", **_record(step, point, repeat, **kw).fields(), "rig_state": {"t_s": step}}


def test_replay_restores_the_repeats_the_skips_and_the_rig_and_goes_on_after_the_last_step():
    events = [
        {"event": "started", "first_step": 0, "n_steps": 6},
        {
            "event": "step_done",
            "step": 0,
            "kind": "prepare",
            "message": "fill",
            "bed_estimate_kg": 2.0,
            "bed_grains": [0.00091, 1500.0],
            "bed_collector_kg": 0.0,
        },
        _done(1, 0, 0),
        _done(2, 0, 1),
        {"event": "step_done", "step": 3, "kind": "skipped", "point": 1, "repeat": 0, "reason": "sensor"},
        {"event": "interrupted", "reason": "Ctrl-C"},
    ]
    resume, state, rig = _replay(events)
    assert resume.replay() == 4
    assert sorted(state.repeats) == [(0, 0), (0, 1)] and state.skipped_points == {1: "sensor"}
    assert state.segment == 1 and rig.restored == {"t_s": 2}
    assert state.bed.vessel_kg == 2.0 and state.bed.grain_key == (0.00091, 1500.0)


def test_replay_of_a_rewound_journal_forgets_the_steps_from_the_damaged_one():
    events = [
        _done(0, 0, 0),
        _done(1, 0, 1),
        _done(2, 1, 0),
        {"event": "rewound", "step": 1, "damaged": ["x"]},
        _done(1, 0, 1, flux_kg_s=4e-3),
    ]
    resume, state, _ = _replay(events)
    assert resume.replay() == 2
    assert sorted(state.repeats) == [(0, 0), (0, 1)] and state.repeats[(0, 1)].flux_kg_s == 4e-3


def test_replay_refuses_a_journal_whose_steps_are_out_of_order():
    resume, _, _ = _replay([_done(0, 0, 0), _done(2, 0, 1)])
    with pytest.raises(UserError, match="out of order at step 2"):
        resume.replay()


def test_a_point_being_redone_when_the_run_stopped_is_pending_with_the_repeats_not_yet_redone():
    events = [
        _done(0, 0, 0),
        _done(1, 0, 1),
        {"event": "resumed", "first_step": 2, "n_steps": 3},
        _done(2, 0, 2, segment=1),
        {"event": "point_redone", "step": 2, "point": 0, "repeats": [0, 1], "reason": "not the same state"},
        {"event": "repeat_redone", **_record(2, 0, 0, segment=1).fields()},
    ]
    resume, state, _ = _replay(events)
    assert resume.replay() == 3
    assert state.pending_redos == {0: (2, [1])} and sorted(state.repeats) == [(0, 0), (0, 2)]
    assert state.segment == 2


# -- the executor ---------------------------------------------------------------------------------


def test_the_executor_finds_a_handler_for_each_kind_of_plan_step_and_refuses_an_unknown_one():
    from labflux.running.runner import Runner

    runner = Runner.__new__(Runner)
    runner.handlers = {AcquireStep: "acquire", OperatorStep: "operator"}
    assert runner._handler_of(AcquireStep(0, 0)) == "acquire"
    assert runner._handler_of(OperatorStep("refill", "add grains", None)) == "operator"
    with pytest.raises(TypeError, match="no handler"):
        runner._handler_of(object())
