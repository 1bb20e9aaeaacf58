import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = ROOT / "protocols"

# Some environments (CI images, this one) set PYTHONDONTWRITEBYTECODE: then each of the
# hundreds of `labflux` children the tests start compiles labflux from source again (0.3-0.6 s
# of CPU each). The suite lets Python keep its bytecode, as it does by default (__pycache__ is
# ignored by git); what a test asserts does not depend on it.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False
#: the DEM tests' guard against a hang, not a speed limit: numba's first compile of the kernels
#: alone took over a minute with other work on the cores (their 60 s limit failed them)
DEM_HANG_S = 900


def labflux_cmd(*args):
    return [sys.executable, "-m", "labflux.cli", *map(str, args)]


def sigint_default():
    """``preexec_fn`` of every child a test starts: SIGINT at its default, as in a terminal's
    foreground, whatever pytest inherited (under ``&``, nohup or some CI runners SIGINT is
    ignored, and a child inherits that, so a Ctrl-C test's SIGINT would do nothing)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def child_env(**extra) -> dict:
    """The environment of a child that runs labflux from this checkout; its Python dumps every
    thread's stack on SIGABRT (``faulthandler``: ``stop_child`` asks for it from a child that hangs)."""
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONFAULTHANDLER": "1", **extra}


def stop_child(proc: subprocess.Popen, sig=signal.SIGINT, timeout_s: float = 60.0) -> int:
    """Send ``sig`` (Ctrl-C) and wait for the child to end; its exit status. A child still there
    after ``timeout_s`` is made to dump its threads' stacks (SIGABRT, ``child_env``'s
    faulthandler), killed, and the test fails with what it wrote: a hang is said, with where it
    hung, and leaves no process behind."""
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        pytest.fail(f"{proc.args[2:]} did not end {timeout_s:g} s after signal {int(sig)}; its stacks:\n{err}")


def popen(argv, **kw) -> subprocess.Popen:
    """``subprocess.Popen`` with SIGINT at its default in the child (``sigint_default``), this
    checkout on its path and the repository as its directory unless given."""
    kw.setdefault("env", child_env())
    kw.setdefault("cwd", ROOT)
    kw.setdefault("preexec_fn", sigint_default)
    return subprocess.Popen([str(a) for a in argv], **kw)


def run_child(argv, timeout=120, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run`` with the same child set-up as ``popen``, output captured as text."""
    kw.setdefault("env", child_env())
    kw.setdefault("cwd", ROOT)
    kw.setdefault("preexec_fn", sigint_default)
    return subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=timeout, **kw)


def run_labflux(*args, timeout=120, **kw):
    """Run the labflux command as a user would, in a subprocess with a timeout."""
    return run_child(labflux_cmd(*args), timeout=timeout, env=child_env(COLUMNS="200"), cwd=kw.get("cwd", ROOT))


def popen_labflux(*args, **kw) -> subprocess.Popen:
    """Start the labflux command as a user would in a terminal (``popen``)."""
    return popen(labflux_cmd(*args), **kw)


@pytest.fixture
def write_protocol(tmp_path):
    """Write a protocol file from TOML text; returns its path."""

    def write(text: str, name: str = "p.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


def run_on_the_sim_rig(protocol_text: str, folder: Path, name: str = "protocol.toml") -> Path:
    """A protocol's text run in this process on the simulated rig, as ``labflux run`` does (no
    child process: a test can patch what the run calls); returns its run folder."""
    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import load_protocol
    from labflux.running.manifest import new_manifest
    from labflux.running.runner import Runner
    from labflux.sim.rig import build_sim_rig
    from labflux.store import RunStore

    path = folder / name
    path.write_text(protocol_text)
    protocol = load_protocol(str(path))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(folder / "out", protocol.name, new_manifest(plan, str(path), "test", rig, "continuum"))
    Runner(plan, rig, store).run()
    return store.run_dir


SMALL_PROTOCOL = """
name = "small"
seed = 7
acquisition_s = 20
repeats = 3
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "unvibrated"
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [30.0, 200.0]
"""


def record_fsyncs(monkeypatch) -> list[str]:
    """The path of every file descriptor passed to os.fsync (the fsync still happens)."""
    synced, real = [], os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return synced


class ConsoleAtTheSimulatedRig:
    """A console operator whose person does what each step says to the simulated world (the
    quality gates check that the vessel was filled): ``console`` prompts, ``world`` changes."""

    def __init__(self, console, world):
        self.console, self.world = console, world
        self.label, self.waits_for_person = console.label, console.waits_for_person

    def perform(self, step, door=None):
        self.console.perform(step, door)
        self.world.apply(step)


@pytest.fixture(autouse=True)
def _no_guardian_outlives_its_test():
    """A run in this process over emulators starts a shaker's guardian (``labflux.safety.guardian``),
    which would go on trying the emulated generator once the test closed it, if the run ended with
    the output unknown: each test ends the guardians it started."""
    yield
    guardian = sys.modules.get("labflux.safety.guardian")
    if guardian is not None:
        guardian.stop_guardians("the test ended", wait_s=3.0)


#: The test files that keep a worker longest (30-140 s each at low load: whole protocols over
#: the emulators, DEM scenes, the browser; `--durations=40` lists their tests). Collected first,
#: so that the four workers (`-n 4 --dist loadfile`) start them at once instead of ending the
#: suite with one worker still in one of them while the others are idle.
LONG_TEST_FILES = (
    "test_bench_faults.py",
    "test_bench_faults_kinds.py",
    "test_guardian.py",
    "test_campaign.py",
    "test_web_browser_roles.py",
    "test_resume_redo.py",
    "test_resume_world.py",
    "test_rig_faults.py",
    "test_dem_executor.py",
    "test_drivers_fuzz.py",
    "test_web_browser.py",
    "test_readme_fits.py",
    "test_dem_analysis.py",
    "test_analysis_cli.py",
    "test_dem_beverloo.py",
    "test_dem_engine.py",
    "test_drivers_sbi.py",
)


def pytest_collection_modifyitems(config, items):
    order = {name: i for i, name in enumerate(LONG_TEST_FILES)}
    items.sort(key=lambda item: order.get(item.path.name, len(order)))  # stable: each file's own order kept


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished quick start (1 repeat × 10 s a point) on the simulated rig, made once a module."""
    out = tmp_path_factory.mktemp("runs")
    res = run_labflux("run", "quickstart", "--out", out, "--quiet", "--repeats", "1", "--acquisition-s", "10")
    assert res.returncode == 0, res.stderr
    return next(p for p in out.iterdir() if p.is_dir())


@pytest.fixture
def runs(tmp_path, finished_run) -> Path:
    """A folder of runs to serve, holding a copy of ``finished_run``."""
    import shutil

    served = tmp_path / "served"
    served.mkdir()
    shutil.copytree(finished_run, served / finished_run.name)
    return served


#: the fault bench's time scale in the tests (``labflux bench faults`` defaults to it too)
FAULT_BENCH_TIME_SCALE = 25.0


@pytest.fixture(scope="module")
def fault_bench_clean(tmp_path_factory):
    """The fault bench's clean cell (no fault injected), once a module: the summary each
    faulted cell is compared with."""
    from labflux.bench.faults import run_cell

    cell = run_cell(None, None, FAULT_BENCH_TIME_SCALE, folder=tmp_path_factory.mktemp("clean"))
    assert cell["ending"] == "redone" and cell["redone"] == 0 and cell["summary"] is not None
    return cell["summary"]
