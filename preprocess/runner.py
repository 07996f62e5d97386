"""The runner: maps the stages over sequences and scan chunks on any concurrent.futures.Executor.

A local process pool by default (``--workers N``); a Dask cluster's executor with
``--scheduler ADDRESS`` (``distributed.Client(address).get_executor()``; the cache folder must be
visible to the workers); ``workers=1`` runs everything in this process. Tasks only name their
inputs (a ``Job`` and a scan range); every stage decides by itself, through the cache, whether
there is anything to do, so a rerun after a kill resumes where it stopped and a rerun after
success does nothing.

Order for a pair (source -> target):
1. pose (chunks) of every source and target sequence; the target's mounting estimate (the
   virtual sensor depends on it);
2. one task graph, each task starting as soon as its inputs exist: map (per sequence) and mesh
   (chunks) of the source -> raycast chunks -> intensity chunks -> virtual shards, per target
   variant (pose-corrected, and without correction when ``shards.uncorrected``); target and
   source shards alongside (they need only the pose stage).
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

from tqdm.auto import tqdm

from adaptlps.preprocess.cache import StageSpec
from adaptlps.preprocess.config import DatasetConfig, PairConfig, PipelineConfig, StageConfigs
from adaptlps.preprocess.stages import aggregate, intensity, mesh, poses, raycast, returns, shards
from adaptlps.preprocess.stages.common import (
    Job,
    Target,
    fingerprint_files,
    open_sequence,
    part_spec,
)
from adaptlps.shared.errors import AdaptLPSError, ConfigError, DataError
from adaptlps.shared.store import open_store

# Longest run of consecutive raycast chunks in one task (25 scans each by default): enough to
# share scenes along a stretch of trajectory, short enough that long sequences still spread
# over every worker.
RUN_CHUNKS = 8


class SerialExecutor(Executor):
    """Runs each task at submission, in this process (``--workers 1``, tests, debugging)."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        """Run ``fn`` now; its result or exception is in the returned future."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(e)
        # KeyboardInterrupt and SystemExit propagate at once: Ctrl-C stops the run here.
        return future


def _worker_init() -> None:
    # One BLAS/OpenMP thread per worker process: the pool already uses every core, and idle
    # BLAS threads spinning on a shared machine slow everything else down.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")


@contextmanager
def make_executor(workers: int = 2, scheduler: str | None = None):
    """The executor to run on: a Dask cluster's, a process pool, or serial.

    Args:
        workers: processes of the local pool (1: serial, in this process).
        scheduler: a Dask scheduler address ("tcp://host:8786"); needs dask.distributed.
    """
    if scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise ConfigError(
                "--scheduler needs dask.distributed: pip install adaptlps[dask]"
            ) from None
        client = Client(scheduler)
        try:
            yield client.get_executor()
        finally:
            client.close()
        return
    if workers <= 1:
        yield SerialExecutor()
        return
    # spawn, not fork: zarr runs an asyncio loop in a thread, which a forked child inherits dead.
    ctx = multiprocessing.get_context("spawn")
    old = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    for v in old:
        os.environ.setdefault(v, "1")
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as pool:
            yield pool
    finally:
        for v, value in old.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def _task(fn: Callable, *args):
    """Run a stage task; the project's errors travel back as plain tuples (picklable)."""
    try:
        return fn(*args)
    except DataError as e:
        return _Failure("DataError", (e.where, e.problem))
    except AdaptLPSError as e:
        return _Failure(type(e).__name__, (str(e),))


@dataclass(frozen=True)
class _Failure:
    kind: str
    args: tuple

    def raise_(self):
        if self.kind == "DataError":
            raise DataError(*self.args)
        if self.kind == "ConfigError":
            raise ConfigError(*self.args)
        raise AdaptLPSError(*self.args)


@dataclass
class Report:
    """What a run did: tasks per stage computed (or found cached), and seconds per stage."""

    computed: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    outputs: list[str] = field(default_factory=list)
    mounting: dict | None = None

    @property
    def total_computed(self) -> int:
        """Tasks that did work."""
        return sum(self.computed.values())


class Pipeline:
    """Runs stages of the configured datasets on an executor.

    Args:
        config: the pipeline configuration.
        executor: where tasks run (see ``make_executor``).
        progress: show a progress bar per stage.
    """

    def __init__(
        self, config: PipelineConfig, executor: Executor | None = None, progress: bool = True
    ):
        self.config = config
        self.executor = executor or SerialExecutor()
        self.progress = progress
        self.report = Report()
        self.task_of: dict[str, str] = {}  # chunk key -> the task that computes it
        self._returns: dict = {}  # return models by target (see ``return_model``)

    @property
    def workers(self) -> int:
        """Tasks the executor runs at once (a process pool's size; else ``[run] workers``)."""
        n = getattr(self.executor, "_max_workers", None)
        if n:
            return int(n)
        return 1 if isinstance(self.executor, SerialExecutor) else int(self.config.run.workers)

    # --- jobs -----------------------------------------------------------------------------------

    def sequences(self, dataset: DatasetConfig) -> dict[str, list[str]]:
        """The sequences of each split of a dataset (``datasets.resolve_splits``)."""
        from adaptlps.preprocess.datasets import resolve_splits

        return resolve_splits(dataset.format, dataset.root, dataset.splits, dataset.name)

    def jobs(self, dataset: DatasetConfig, stages: StageConfigs) -> dict[str, list[Job]]:
        """A Job per sequence, by split."""
        out = {}
        for split, names in self.sequences(dataset).items():
            out[split] = []
            for s in names:
                # One reader per sequence: its length, and exactly the files it reads.
                reader = open_sequence(dataset, s, labels=False, require_poses=False)
                out[split].append(
                    Job(
                        dataset,
                        s,
                        stages,
                        self.config.run.cache_dir,
                        self.config.run.chunk_scans,
                        fingerprint_files(str(dataset.root), s, reader.input_files()),
                        len(reader),
                    )
                )
        return out

    # --- execution ------------------------------------------------------------------------------

    def _run(self, tasks: list[Task]) -> None:
        """Run a task graph: each task once its dependencies are done; a progress bar per stage.

        Executor tasks run as soon as their inputs exist, so stages overlap (the intensity of a
        chunk starts when its raycast chunk is done; source and target shards fill the cores
        while the map is built). Local tasks (assembling a stage from its parts: quick file
        moves) run here, in order.
        """
        keys = {t.key for t in tasks}
        pending = {t.key: t for t in tasks}
        done: set[str] = set()
        running: dict[Future, Task] = {}
        stages = list(dict.fromkeys(t.stage for t in tasks if not t.local))
        bars = {}
        for k, name in enumerate(stages):
            total = sum(t.units for t in tasks if t.stage == name and not t.local)
            self.report.computed[name] = self.report.computed.get(name, 0) + total
            bars[name] = tqdm(
                total=total,
                desc=name,
                position=k,
                leave=True,
                disable=not self.progress,
                unit="part",
            )
        first: dict[str, float] = {}
        last: dict[str, float] = {}

        def finished(t: Task, result) -> None:
            if isinstance(result, _Failure):
                result.raise_()
            done.add(t.key)
            if not t.local:
                bars[t.stage].update(t.units)
                last[t.stage] = time.perf_counter()

        try:
            while pending or running:
                progressed = True
                while progressed:
                    progressed = False
                    for key in list(pending):
                        t = pending[key]
                        if all(d in done or d not in keys for d in t.deps):
                            del pending[key]
                            if t.local:
                                finished(t, _task(t.fn, *t.args))
                            else:
                                first.setdefault(t.stage, time.perf_counter())
                                running[self.executor.submit(_task, t.fn, *t.args)] = t
                            progressed = True
                if not running:
                    if pending:
                        raise RuntimeError(f"task graph cannot progress: {sorted(pending)[:5]}")
                    break
                finished_now, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in finished_now:
                    t = running.pop(f)
                    finished(t, f.result())
        except BaseException:
            for f in running:
                f.cancel()
            raise
        finally:
            for bar in bars.values():
                bar.close()
        for name in first:
            self.report.seconds[name] = (
                self.report.seconds.get(name, 0.0) + last.get(name, first[name]) - first[name]
            )

    def _chunked(
        self,
        name: str,
        jobs: Sequence[Job],
        spec_fn,
        chunk_fn,
        run_fn,
        deps=None,
        runs: tuple[Callable, int] | None = None,
    ) -> list[Task]:
        """Chunk tasks of the jobs whose stage output is not current, and their assembly.

        Task keys: ``name:dataset/sequence:start`` for chunks, ``name:dataset/sequence`` for
        the assembled stage. ``deps(job, start)`` gives a chunk's dependencies.

        ``runs = (runs_fn, per_job)`` makes tasks of consecutive chunks instead: each job's
        missing chunks in at most ``per_job`` contiguous runs (and at most ``RUN_CHUNKS``
        chunks each), ``runs_fn(job, ((start, stop), ...))``; a run's key is its first chunk's,
        and ``self.task_of`` maps every chunk key to the key of the task that computes it.
        """
        tasks = []
        skipped = 0
        for j in jobs:
            spec: StageSpec = spec_fn(j)
            if spec.is_current():
                skipped += 1
                continue
            seq = f"{name}:{j.dataset.name}/{j.sequence}"
            missing = [(a, b) for a, b in j.chunks() if not part_spec(spec, a, b).is_current()]
            if runs is None:
                groups = [[c] for c in missing]
            else:
                groups = _contiguous(missing, max(runs[1], -(-len(missing) // RUN_CHUNKS)))
            parts = []
            for group in groups:
                key = f"{seq}:{group[0][0]}"
                fn, args = (
                    (chunk_fn, (j, *group[0])) if runs is None else (runs[0], (j, tuple(group)))
                )
                task_deps = {d for a, _ in group for d in (deps(j, a) if deps else ())}
                tasks.append(Task(key, name, fn, args, tuple(sorted(task_deps)), units=len(group)))
                parts.append(key)
                self.task_of.update({f"{seq}:{a}": key for a, _ in group})
            tasks.append(Task(seq, name, run_fn, (j,), tuple(parts), local=True))
        self.report.skipped[name] = self.report.skipped.get(name, 0) + skipped
        self.report.computed.setdefault(name, 0)
        return tasks

    def run_poses(self, jobs: Sequence[Job]) -> None:
        """The pose stage of every job."""
        self._run(
            self._chunked("pose", jobs, poses.pose_spec, poses.run_pose_chunk, poses.run_pose)
        )

    def mounting(self, jobs: Sequence[Job]) -> dict:
        """The estimated sensor mounting of a dataset, from its pose stage."""
        return poses.mounting_estimate([open_store(poses.pose_spec(j).path) for j in jobs])

    def return_model(self, tgt: DatasetConfig, jobs_by_split, mounting, stages: StageConfigs):
        """The target's return model (keep probability per row and column bin), or None.

        Estimated from the target's training split (every split when it has none), with the
        virtual sensor's mounting; once per pipeline and target.
        """
        cfg = stages.raycast
        if cfg.return_model == "off":
            return None
        jobs = jobs_by_split.get("train") or [j for js in jobs_by_split.values() for j in js]
        sensor = shards.target_for(tgt, mounting, stages, True).sensor
        key = (
            tgt.name,
            tuple(j.data_key for j in jobs),
            sensor,
            cfg.return_model_bins,
            cfg.return_model_scans,
        )
        if key not in self._returns:
            self._returns[key] = returns.estimate_return_model(
                tgt,
                [j.sequence for j in jobs],
                sensor,
                cfg.return_model_bins,
                cfg.return_model_scans,
            )
        return self._returns[key]

    def virtual_scans(self, pair: PairConfig) -> Report:
        """Virtual, target and source shards for a pair (every stage they need)."""
        cfg = self.config
        src, tgt = cfg.dataset(pair.source), cfg.dataset(pair.target)
        src_jobs = self.jobs(src, pair.stages)
        tgt_jobs = self.jobs(tgt, pair.stages)
        all_src = [j for js in src_jobs.values() for j in js]
        all_tgt = [j for js in tgt_jobs.values() for j in js]
        # 1. pose of both datasets; the target's mounting (the virtual sensor depends on it).
        self.run_poses(all_src + all_tgt)
        mounting = self.mounting(all_tgt) if _needs_mounting(pair.stages) else None
        self.report.mounting = mounting
        variants = [True] + ([False] if pair.stages.shards.uncorrected else [])
        keep = self.return_model(tgt, tgt_jobs, mounting, pair.stages)
        targets = [shards.target_for(tgt, mounting, pair.stages, c, keep) for c in variants]
        # 2. one graph: map and mesh -> raycast chunks -> intensity chunks -> virtual shards;
        # target and source shards (they need only the pose stage) alongside.
        tasks = []
        map_done = set()
        for j in all_src:
            if aggregate.map_spec(j).is_current():
                map_done.add(j.sequence)
            else:
                tasks.append(Task(f"map:{src.name}/{j.sequence}", "map", aggregate.run_map, (j,)))
        self.report.skipped["map"] = self.report.skipped.get("map", 0) + len(map_done)
        self.report.computed.setdefault("map", 0)
        tasks += self._chunked("mesh", all_src, mesh.mesh_spec, mesh.run_mesh_chunk, mesh.run_mesh)
        params = asdict(pair.stages)
        shard_jobs = []
        for target in targets:
            jobs = [j.with_target(target) for j in all_src]
            ray, inten = f"raycast{target.suffix}", f"intensity{target.suffix}"

            def ray_deps(j, a):
                return (f"map:{src.name}/{j.sequence}", f"mesh:{src.name}/{j.sequence}")

            def int_deps(j, a, ray=ray):
                chunk = f"{ray}:{src.name}/{j.sequence}:{a}"
                return (self.task_of.get(chunk, chunk), f"mesh:{src.name}/{j.sequence}")

            # Raycast in runs of consecutive chunks, so that a worker reuses its scenes; as many
            # runs per sequence as it takes to keep every worker busy.
            per_job = -(-self.workers // max(len(jobs) * len(targets), 1))
            ray_tasks = self._chunked(
                ray,
                jobs,
                raycast.raycast_spec,
                raycast.run_raycast_chunk,
                raycast.run_raycast,
                ray_deps,
                runs=(raycast.run_raycast_chunks, per_job),
            )
            int_tasks = self._chunked(
                inten,
                jobs,
                intensity.intensity_spec,
                intensity.run_intensity_chunk,
                intensity.run_intensity,
                int_deps,
            )
            # A raycast stage is assembled (its parts moved) only after the intensity chunks
            # that read those parts are done.
            int_keys = {t.key for t in int_tasks}
            for t in ray_tasks:
                if t.local:
                    seq = t.key.split(":", 1)[1]
                    t.deps = t.deps + tuple(k for k in int_keys if k.startswith(f"{inten}:{seq}:"))
            tasks += ray_tasks + int_tasks
            for split, js in src_jobs.items():
                sj = shards.ShardJob(
                    "virtual",
                    split,
                    src,
                    tuple(j.with_target(target) for j in js),
                    cfg.run.shards_dir,
                    target.pose_corrected,
                    src.name,
                    tgt.name,
                    {
                        **params,
                        "virtual_sensor": target.sensor.to_dict(),
                        "mounting_estimate": mounting,
                    },
                )
                deps = tuple(
                    f"{stage}:{src.name}/{j.sequence}" for j in js for stage in (ray, inten)
                )
                shard_jobs.append((sj, deps))
        shard_jobs += [
            (sj, ())
            for sj in self._dataset_shard_jobs(
                tgt, tgt_jobs, "target", params, variants, src.name, tgt.name
            )
        ]
        shard_jobs += [
            (sj, ())
            for sj in self._dataset_shard_jobs(
                src, src_jobs, "source", params, variants, src.name, ""
            )
        ]
        tasks += self._shard_tasks(shard_jobs)
        self._run(tasks)
        return self.report

    def _dataset_shard_jobs(
        self, dataset, jobs_by_split, role, params, variants, source_name, target_name
    ):
        return [
            shards.ShardJob(
                role,
                split,
                dataset,
                tuple(jobs),
                self.config.run.shards_dir,
                corrected,
                source_name if role == "source" else "",
                target_name if role == "target" else "",
                params,
            )
            for corrected in variants
            for split, jobs in jobs_by_split.items()
        ]

    def _shard_tasks(self, shard_jobs: list[tuple[shards.ShardJob, tuple]]) -> list[Task]:
        tasks = []
        for sj, deps in shard_jobs:
            self.report.outputs.append(str(sj.path))
            if shards.shard_spec(sj).is_current():
                self.report.skipped["shards"] = self.report.skipped.get("shards", 0) + 1
            else:
                tasks.append(Task(f"shards:{sj.path}", "shards", shards.run_shards, (sj,), deps))
        self.report.skipped.setdefault("shards", 0)
        self.report.computed.setdefault("shards", 0)
        return tasks

    def dataset_shards(self, name: str, roles: Sequence[str] = ("target", "source")) -> Report:
        """Target and/or source shard stores of one dataset (pose stage included)."""
        ds = self.config.dataset(name)
        stages = self.config.stages
        jobs = self.jobs(ds, stages)
        variants = [True] + ([False] if stages.shards.uncorrected else [])
        self.run_poses([j for js in jobs.values() for j in js])
        params = asdict(stages)
        shard_jobs = []
        for role in roles:
            shard_jobs += self._dataset_shard_jobs(
                ds,
                jobs,
                role,
                params,
                variants,
                name if role == "source" else "",
                name if role == "target" else "",
            )
        self._run(self._shard_tasks([(sj, ()) for sj in shard_jobs]))
        return self.report


@dataclass
class Task:
    """A node of the task graph: ``fn(*args)`` once every task in ``deps`` is done.

    Attributes:
        key: unique name (dependencies refer to it; a dependency absent from the graph counts
            as done: its output was already cached).
        stage: the stage it belongs to (progress bar, report).
        local: run in this process (assembling a stage from its parts), not on the executor.
        units: the chunks it computes (progress and the report count chunks, not tasks).
    """

    key: str
    stage: str
    fn: Callable
    args: tuple
    deps: tuple = ()
    local: bool = False
    units: int = 1


def _contiguous(items: list, n: int) -> list[list]:
    """``items`` in ``n`` (or fewer, when shorter) contiguous groups, sizes differing by <= 1."""
    n = max(1, min(n, len(items)))
    size, extra = divmod(len(items), n)
    out, i = [], 0
    for g in range(n):
        k = size + (g < extra)
        out.append(items[i : i + k])
        i += k
    return [g for g in out if g]


def _needs_mounting(stages: StageConfigs) -> bool:
    return (
        stages.raycast.target_height_m == "estimated" or stages.raycast.target_tilt == "estimated"
    )


def target_of(pipeline: Pipeline, pair: PairConfig, pose_corrected: bool = True) -> Target:
    """The virtual sensor of a pair (runs the target's pose stage if needed)."""
    tgt = pipeline.config.dataset(pair.target)
    by_split = pipeline.jobs(tgt, pair.stages)
    jobs = [j for js in by_split.values() for j in js]
    mounting = None
    if _needs_mounting(pair.stages):
        pipeline.run_poses(jobs)
        mounting = pipeline.mounting(jobs)
    keep = pipeline.return_model(tgt, by_split, mounting, pair.stages)
    return shards.target_for(tgt, mounting, pair.stages, pose_corrected, keep)
