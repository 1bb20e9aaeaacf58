"""Many DEM scenes at once on Dask distributed: a LocalCluster of worker processes (the
default), an existing scheduler, or a SLURM/PBS cluster started from a dask-jobqueue spec.

A scene is a pure function of its file and the engine version, so its result is cached by
scene hash (``cache.store_result``, atomic). The client submits only the scenes whose result is
missing and writes each result as it arrives, so a sweep stopped anywhere (Ctrl-C, the client
killed, a worker lost, a job's walltime) resumes by computing what is still missing. Dask
reschedules a lost worker's scene on another; a scene that raises is retried once and then
reported with its error while the sweep goes on. Workers run one numba thread each
(``NUMBA_NUM_THREADS=1``); the kernels release the GIL and are compiled once per machine
(numba's on-disk cache), so heartbeats are not missed.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from labflux.errors import UserError
from labflux.sim.dem.cache import load_cached_result, result_dict, results_dir, store_result
from labflux.sim.dem.scene import Scene, parse_scene
from labflux.tomlfile import read_toml

#: What one core does, measured on the LIGGGHTS settled bed (docs/dem.md): the basis of the
#: compute estimates a dry run prints.
PARTICLE_STEPS_PER_CORE_S = 4.0e6
#: Bytes of engine state per grain (positions, velocities, forces, neighbour list and contact
#: history), for the memory check before submission; an upper estimate.
BYTES_PER_GRAIN = 4096
MISSING_HINT = "the DEM scene executor needs Dask distributed: pip install 'labflux[cluster]'"


@dataclass(frozen=True)
class ExecutorOptions:
    """Where scenes run: ``workers`` local processes (default: one per core), an existing
    ``scheduler`` (tcp://HOST:8786), or a dask-jobqueue ``cluster_file``."""

    workers: int | None = None
    scheduler: str | None = None
    cluster_file: Path | None = None

    def __post_init__(self):
        given = [
            n
            for n, v in (("--workers", self.workers), ("--scheduler", self.scheduler), ("--cluster", self.cluster_file))
            if v is not None
        ]
        if len(given) > 1:
            raise UserError(f"give one of --workers, --scheduler, --cluster (got {', '.join(given)})")
        if self.workers is not None and not 1 <= self.workers <= 1024:
            raise UserError(f"--workers must be between 1 and 1024 (got {self.workers})")

    @property
    def cores(self) -> int | None:
        """Cores the estimate may count on (None: unknown until the cluster answers)."""
        if self.scheduler or self.cluster_file:
            return None
        return self.workers or os.cpu_count() or 1

    def describe(self) -> str:
        if self.scheduler:
            return f"the Dask scheduler at {self.scheduler}"
        if self.cluster_file:
            return f"the cluster of {self.cluster_file}"
        return f"{self.cores} local worker process(es)"


def _distributed():
    try:
        import distributed  # optional (labflux[cluster]), and heavy: only when scenes go to Dask
    except ImportError:
        raise UserError(MISSING_HINT) from None
    return distributed


class ClusterSpec:
    """A dask-jobqueue cluster from a TOML file::

    [cluster]
    kind = "slurm"        # or "pbs"
    queue = "short"
    cores = 16            # per job
    memory = "32GB"       # per job
    walltime = "04:00:00"
    jobs = 8              # how many jobs to start
    # account = "...", job_extra_directives = ["--qos=normal"]
    """

    KINDS = {"slurm": "SLURMCluster", "pbs": "PBSCluster"}
    KEYS = {"kind", "queue", "cores", "memory", "walltime", "jobs", "account", "job_extra_directives"}

    def __init__(self, path: Path):
        data = read_toml(Path(path), "cluster file").get("cluster")
        if not isinstance(data, dict):
            raise UserError(f"{path}: needs a [cluster] table (kind, queue, cores, memory, walltime, jobs)")
        unknown = sorted(set(data) - self.KEYS)
        if unknown:
            raise UserError(f"{path}: cluster.{unknown[0]}: unknown key (allowed: {', '.join(sorted(self.KEYS))})")
        for key in ("kind", "cores", "memory", "walltime"):
            if key not in data:
                raise UserError(f"{path}: cluster.{key}: required key is missing")
        if data["kind"] not in self.KINDS:
            raise UserError(f"{path}: cluster.kind must be one of {', '.join(self.KINDS)} (got {data['kind']!r})")
        if not isinstance(data["cores"], int) or data["cores"] < 1:
            raise UserError(f"{path}: cluster.cores must be a whole number ≥ 1 (got {data['cores']!r})")
        self.path, self.data = Path(path), data

    def start(self):
        try:
            import dask_jobqueue  # optional (labflux[cluster]): only for a --cluster file
        except ImportError:
            raise UserError("a --cluster file needs dask-jobqueue: pip install 'labflux[cluster]'") from None
        d = dict(self.data)
        kind, jobs = d.pop("kind"), int(d.pop("jobs", 1))
        # one single-threaded worker process per core: scenes are CPU-bound and hold no GIL
        cluster = getattr(dask_jobqueue, self.KINDS[kind])(
            processes=d["cores"], job_script_prologue=["export NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1"], **d
        )
        cluster.scale(jobs=jobs)
        return cluster


def open_client(options: ExecutorOptions):
    """A Dask client for ``options`` and a function that closes what was started for it."""
    distributed = _distributed()
    # Dask's own chatter (workers starting and closing) is not for the person at the terminal
    logging.getLogger("distributed").setLevel(logging.ERROR)
    if options.scheduler:
        try:
            client = distributed.Client(options.scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise UserError(f"--scheduler {options.scheduler}: cannot connect ({exc})") from None
        return client, client.close
    if options.cluster_file:
        cluster = ClusterSpec(options.cluster_file).start()
    else:
        cluster = distributed.LocalCluster(
            n_workers=options.cores,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
            env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "NUMBA_THREADING_LAYER": "omp"},
        )
    client = distributed.Client(cluster)

    def close():
        client.close()
        cluster.close()

    return client, close


def compute_scene(scene_data: dict, expected_hash: str, settle_cache: str | None = None) -> dict:
    """The task a worker runs: rebuild the scene, check it is the one submitted, run it on one
    thread, and return its result (with the worker's address). ``settle_cache``: where the
    settled bed is kept (default: the DEM cache)."""
    from labflux.sim.dem.runner import run_scene  # the engine (numba): not for a dry run's estimate of the scenes

    scene = parse_scene(scene_data, where=str(scene_data.get("name", "scene")))
    if scene.hash() != expected_hash:
        raise RuntimeError(f"scene {scene.name} changed in transit: hash {scene.hash()}, submitted {expected_hash}")
    result = result_dict(run_scene(scene, threads=1, cache_dir=Path(settle_cache) if settle_cache else None))
    try:
        from distributed import get_worker  # optional: a scene run in this process has no worker

        result["worker"] = get_worker().address
    except (ImportError, ValueError):
        result["worker"] = "local"
    return result


@dataclass
class SceneOutcome:
    """How one scene of a sweep ended."""

    scene: Scene
    label: str  #: the scene file, or the scene's name
    scene_hash: str
    result: dict | None = None
    error: str | None = None
    cached: bool = False
    wall_s: float = 0.0
    worker: str | None = None

    def as_json(self) -> dict:
        """JSON-ready (an infinite or missing error is null)."""
        r = self.result or {}

        def number(v):
            return v if isinstance(v, (int, float)) and math.isfinite(v) else None

        return {
            "scene": self.label,
            "scene_hash": self.scene_hash,
            "flux_kg_s": number(r.get("flux_kg_s")),
            "flux_stderr_kg_s": number(r.get("flux_err_kg_s")),
            "cached": self.cached,
            "wall_s": round(self.wall_s, 3),
            "worker": self.worker,
            "error": self.error,
        }


def scene_memory_bytes(scene: Scene) -> int:
    """An upper estimate of one scene's engine memory."""
    count = scene.fill.count
    if count is None:
        c, g = scene.container, scene.grains
        volume = c.box_x_mm * c.box_y_mm * (scene.fill.z_high_mm - scene.fill.z_low_mm)
        count = int(scene.fill.volume_fraction * volume / (math.pi / 6 * g.diameter_mm**3)) + 1
    return BYTES_PER_GRAIN * count + 64 * 2**20


def estimated_core_s(scene: Scene) -> float:
    """At most: the settle and the longest flow at the measured throughput of one core."""
    count = scene.fill.count or 10_000
    steps = (
        scene.run.settle_s / scene.base_dt() + (scene.run.duration_s or scene.run.max_duration_s) / scene.resolved_dt()
    )
    return count * steps / PARTICLE_STEPS_PER_CORE_S


@dataclass
class Sweep:
    """Scenes to compute, by hash (a scene asked for twice is computed once)."""

    scenes: dict[str, tuple[Scene, str]] = field(default_factory=dict)

    @classmethod
    def of(cls, scenes: Iterable[tuple[Scene, str]]) -> Sweep:
        sweep = cls()
        for scene, label in scenes:
            sweep.scenes.setdefault(scene.hash(), (scene, label))
        return sweep

    def missing(self, cache: Path) -> list[str]:
        return [h for h, (s, _) in self.scenes.items() if load_cached_result(s, cache) is None]


def run_sweep(
    sweep: Sweep,
    options: ExecutorOptions,
    cache: Path | None = None,
    on_outcome: Callable[[SceneOutcome], None] | None = None,
    on_status: Callable[[str], None] | None = None,
    settle_cache: Path | None = None,
) -> list[SceneOutcome]:
    """Compute every scene of ``sweep`` whose result is not in ``cache``; return one outcome a
    scene (cached ones first), calling ``on_outcome`` as each is known and ``on_status`` with
    one line of progress (done, running, queued, the ETA from the throughput so far).
    ``settle_cache``: where the workers keep settled beds (default: the DEM cache)."""
    cache = cache or results_dir()
    outcomes: list[SceneOutcome] = []

    def report(o: SceneOutcome) -> None:
        outcomes.append(o)
        if on_outcome is not None:
            on_outcome(o)

    todo = []
    for h, (scene, label) in sweep.scenes.items():
        cached = load_cached_result(scene, cache)
        if cached is not None:
            report(SceneOutcome(scene, label, h, cached, cached=True, worker=cached.get("worker")))
        else:
            todo.append(h)
    if not todo:
        return outcomes
    distributed = _distributed()
    client, close = open_client(options)
    futures = {}
    try:
        _check_memory(client, [sweep.scenes[h][0] for h in todo])
        t0 = time.perf_counter()
        for h in todo:
            scene, _ = sweep.scenes[h]
            fut = client.submit(
                compute_scene,
                scene.model_dump(mode="json"),
                h,
                str(settle_cache) if settle_cache else None,
                key=f"dem-scene-{h}-{os.getpid()}",
                pure=False,
                retries=1,
            )
            futures[fut] = h
        done = 0
        if on_status is not None:
            on_status(
                f"DEM scenes: {len(outcomes)} cached, 0 of {len(todo)} computed, {len(todo)} queued on "
                f"{options.describe()}"
            )
        for fut in distributed.as_completed(list(futures)):
            h = futures[fut]
            scene, label = sweep.scenes[h]
            wall = time.perf_counter() - t0
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - reported per scene, the sweep goes on
                report(SceneOutcome(scene, label, h, error=f"{type(exc).__name__}: {exc}", wall_s=wall))
            else:
                store_result(scene, result, cache)  # as it arrives: a stopped sweep keeps it
                report(
                    SceneOutcome(
                        scene, label, h, result, wall_s=float(result.get("wall_s", wall)), worker=result.get("worker")
                    )
                )
            done += 1
            if on_status is not None:
                rate = done / (time.perf_counter() - t0)
                left = (len(todo) - done) / rate if rate > 0 else math.inf
                on_status(
                    f"DEM scenes: {done} of {len(todo)} computed ({len(outcomes) - done} cached), "
                    f"{len(todo) - done} running or queued, about {format_wall_s(left)} left"
                )
    finally:
        for fut in futures:
            fut.cancel()
        close()
    return outcomes


def _check_memory(client, scenes: list[Scene]) -> None:
    """Refuse a scene no worker could hold, before anything is submitted."""
    workers = client.scheduler_info().get("workers", {})
    limits = [w.get("memory_limit") or 0 for w in workers.values()]
    limit = max(limits) if limits and all(limits) else None
    if limit is None:
        return
    for scene in scenes:
        need = scene_memory_bytes(scene)
        if need > 0.8 * limit:  # workers pause at 80 % of their limit
            raise UserError(
                f"scene {scene.name} needs about {need / 2**30:.1f} GiB, more than 80 % of a worker's "
                f"{limit / 2**30:.1f} GiB; give the workers more memory or fewer grains"
            )


def format_wall_s(s: float) -> str:
    """A wall time for people: s, min or h ("?" when unknown)."""
    if not math.isfinite(s):
        return "?"
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


def load_options(workers: int | None, scheduler: str | None, cluster_file: str | None) -> ExecutorOptions | None:
    """The executor the options ask for, or None when none was asked for."""
    if workers is None and scheduler is None and cluster_file is None:
        return None
    return ExecutorOptions(workers, scheduler, Path(cluster_file) if cluster_file else None)


__all__ = [
    "ExecutorOptions",
    "SceneOutcome",
    "Sweep",
    "compute_scene",
    "estimated_core_s",
    "format_wall_s",
    "load_options",
    "open_client",
    "run_sweep",
]
