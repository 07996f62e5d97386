"""The runner: maps the stages over sequences and their parts on any concurrent.futures.Executor.

Where tasks run is ``adaptlps.preprocess.executor`` (a process pool, a Dask cluster or this
process). Tasks only name their inputs (a ``Job`` and a scan range); every stage decides by
itself, through the cache, whether there is anything to do, so a rerun after a kill resumes
where it stopped and a rerun after success does nothing.

The task graph comes from the stages' descriptors (``stages.graph.Stage``, one ``STAGE`` per
stage module): a task's key is ``task_key(stage, job, part)``, and its dependencies are the
tasks of the stage's ``upstream`` stages for the same job (a dependency absent from the graph
is already cached).

Order for a pair (source -> target):
1. pose (parts) of every source and target sequence; the target's mounting estimate (the
   virtual sensor depends on it);
2. one task graph, each task starting as soon as its inputs exist: map (per sequence) and mesh
   (parts) of the source -> raycast parts -> intensity parts -> virtual shards, per virtual
   sensor (pose-corrected, and without correction when ``shards.uncorrected``); target and
   source shards alongside (they need only the pose stage).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import asdict, dataclass, field

from tqdm.auto import tqdm

from adaptlps.preprocess.config import DatasetConfig, PairConfig, PipelineConfig, StageConfigs
from adaptlps.preprocess.executor import Failure, SerialExecutor, Timed, run_timed
from adaptlps.preprocess.stages import aggregate, intensity, mesh, poses, raycast, returns, shards
from adaptlps.preprocess.stages.graph import PART, SEQUENCE, Stage, topological
from adaptlps.preprocess.stages.job import Job, VirtualSensor
from adaptlps.preprocess.stages.parts import part_spec
from adaptlps.preprocess.stages.scans import fingerprint_files, open_sequence
from adaptlps.shared.store import open_store

# Every stage the runner schedules, each after its upstream stages.
STAGES: tuple[Stage, ...] = tuple(
    topological(
        [poses.STAGE, aggregate.STAGE, mesh.STAGE, raycast.STAGE, intensity.STAGE, shards.STAGE]
    )
)

# Most consecutive raycast parts in one task (25 scans each by default): enough to share scenes
# along a stretch of trajectory, few enough that long sequences still spread over every worker.
MAX_PARTS_PER_TASK = 8


def task_key(stage: Stage, job: Job | shards.ShardJob, part: int | None = None) -> str:
    """The key of a stage's task for a job: the one way the task graph names its nodes.

    ``<stage>[@target]:<dataset>/<sequence>`` for a sequence stage or the assembly of a
    per-part stage, ``...:<start>`` for the part starting at scan ``start``, and
    ``shards:<path>`` for a shard store.
    """
    if isinstance(job, shards.ShardJob):
        return f"{stage.name}:{job.path}"
    key = f"{stage.store_name(job)}:{job.dataset.name}/{job.sequence}"
    return key if part is None else f"{key}:{part}"


@dataclass
class Task:
    """A node of the task graph: ``fn(*args)`` once every task in ``deps`` is done.

    Attributes:
        key: unique name, ``task_key(...)`` (dependencies refer to it; a dependency absent from
            the graph counts as done: its output was already cached).
        stage: the stage it belongs to, as named in the report (``raycast@nuscenes``).
        fn, args: what it runs.
        deps: the keys of the tasks it waits for.
        blocks: the keys of tasks that must wait for it although they do not read its output:
            the assembly of an upstream stage whose parts it reads (assembly moves them).
        local: run in this process (assembling a stage from its parts), not on the executor.
        units: the parts it computes (progress and the report count parts, not tasks).
    """

    key: str
    stage: str
    fn: Callable
    args: tuple
    deps: tuple = ()
    blocks: tuple = ()
    local: bool = False
    units: int = 1


@dataclass
class Report:
    """What a run did: tasks per stage computed (or found cached), and its time per stage.

    ``seconds`` is a stage's wall-clock span (its first task's start to its last task's end;
    stages overlap), ``cpu_seconds`` the CPU its tasks cost, every process together (the
    assembly of per-part stages, done in the main process, included).
    """

    computed: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: dict[str, float] = field(default_factory=dict)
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
        executor: where tasks run (see ``executor.make_executor``).
        progress: show a progress bar per stage.
    """

    def __init__(
        self, config: PipelineConfig, executor: Executor | None = None, progress: bool = True
    ):
        self.config = config
        self.executor = executor or SerialExecutor()
        self.progress = progress
        self.report = Report()
        self.task_of: dict[str, str] = {}  # part key -> the key of the task that computes it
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
                        self.config.run.part_scans,
                        fingerprint_files(str(dataset.root), s, reader.input_files()),
                        len(reader),
                    )
                )
        return out

    # --- the task graph -------------------------------------------------------------------------

    def _deps(self, stage: Stage, job: Job, parts: Sequence[tuple[int, int]] = ()) -> tuple:
        """The tasks a task of ``stage`` for ``job`` (computing ``parts``) waits for.

        The same job's task of every upstream stage: its assembled store, or for a stage read
        part by part (``part_upstream``) the tasks of the same parts. Per-target upstream stages
        count only for a job with a virtual sensor (a target or source shard store has none).
        """
        deps = set()
        for up in stage.upstream:
            if up.per_target and job.virtual_sensor is None:
                continue
            if up in stage.part_upstream:
                deps |= {self.task_of.get(k, k) for k in (task_key(up, job, a) for a, _ in parts)}
            else:
                deps.add(task_key(up, job))
        return tuple(sorted(deps))

    def _sequence_tasks(self, stage: Stage, jobs: Sequence[Job], run: Callable) -> list[Task]:
        """One task per job whose stage store is not current: ``run(job)``."""
        assert stage.granularity == SEQUENCE, stage.name
        tasks = [
            Task(task_key(stage, j), stage.store_name(j), run, (j,), self._deps(stage, j))
            for j in jobs
            if not stage.spec(j).is_current()
        ]
        self._count(stage.name, len(jobs) - len(tasks))
        return tasks

    def _part_tasks(
        self,
        stage: Stage,
        jobs: Sequence[Job],
        run_part: Callable,
        assemble: Callable,
        batch: tuple[Callable, int] | None = None,
    ) -> list[Task]:
        """Part tasks of the jobs whose stage store is not current, and their assembly.

        One task per missing part, ``run_part(job, start, stop)``, then one local task per job,
        ``assemble(job)``, once its parts are done. ``batch = (run_parts, per_job)`` makes tasks
        of consecutive parts instead: each job's missing parts in at most ``per_job`` contiguous
        groups (and at most ``MAX_PARTS_PER_TASK`` parts each), ``run_parts(job, ((start, stop),
        ...))``; such a task's key is its first part's, and ``self.task_of`` maps every part's
        key to the key of the task that computes it.
        """
        assert stage.granularity == PART, stage.name
        tasks = []
        skipped = 0
        for j in jobs:
            spec = stage.spec(j)
            if spec.is_current():
                skipped += 1
                continue
            name = stage.store_name(j)
            missing = [(a, b) for a, b in j.parts() if not part_spec(spec, a, b).is_current()]
            if batch is None:
                groups = [[p] for p in missing]
            else:
                n = max(batch[1], -(-len(missing) // MAX_PARTS_PER_TASK))
                groups = _contiguous(missing, n)
            # An upstream stage read part by part is assembled (its parts linked) after them.
            blocks = tuple(task_key(up, j) for up in stage.part_upstream)
            keys = []
            for group in groups:
                key = task_key(stage, j, group[0][0])
                if batch is None:
                    fn, args = run_part, (j, *group[0])
                else:
                    fn, args = batch[0], (j, tuple(group))
                deps = self._deps(stage, j, group)
                tasks.append(Task(key, name, fn, args, deps, blocks, units=len(group)))
                keys.append(key)
                self.task_of.update({task_key(stage, j, a): key for a, _ in group})
            tasks.append(Task(task_key(stage, j), name, assemble, (j,), tuple(keys), local=True))
        self._count(stage.store_name(jobs[0]) if jobs else stage.name, skipped)
        return tasks

    def _shard_tasks(self, shard_jobs: Sequence[shards.ShardJob]) -> list[Task]:
        """A task per shard store that is not current, after its sequences' upstream tasks."""
        tasks = []
        skipped = 0
        for sj in shard_jobs:
            self.report.outputs.append(str(sj.path))
            if shards.shard_spec(sj).is_current():
                skipped += 1
                continue
            key = task_key(shards.STAGE, sj)
            deps = tuple(sorted({d for j in sj.jobs for d in self._deps(shards.STAGE, j)}))
            tasks.append(Task(key, shards.STAGE.name, shards.run_shards, (sj,), deps))
        self._count(shards.STAGE.name, skipped)
        return tasks

    def _count(self, name: str, skipped: int) -> None:
        self.report.skipped[name] = self.report.skipped.get(name, 0) + skipped
        self.report.computed.setdefault(name, 0)

    # --- execution ------------------------------------------------------------------------------

    def _run(self, tasks: list[Task]) -> None:
        """Run a task graph: each task once its dependencies are done; a progress bar per stage.

        Executor tasks run as soon as their inputs exist, so stages overlap (the intensity of a
        part starts when its raycast part is done; source and target shards fill the cores
        while the map is built). Local tasks (assembling a stage from its parts: hard links
        and metadata, quick) run here, in order.
        """
        keys = {t.key for t in tasks}
        pending = {t.key: t for t in tasks}
        for t in tasks:
            for b in t.blocks:
                if b in pending:
                    pending[b].deps += (t.key,)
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

        def finished(t: Task, timed: Timed) -> None:
            if isinstance(timed.result, Failure):
                timed.result.raise_()
            cpu = self.report.cpu_seconds
            cpu[t.stage] = cpu.get(t.stage, 0.0) + timed.cpu_s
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
                                finished(t, run_timed(t.fn, *t.args))
                            else:
                                first.setdefault(t.stage, time.perf_counter())
                                running[self.executor.submit(run_timed, t.fn, *t.args)] = t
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

    # --- what the commands run ------------------------------------------------------------------

    def run_poses(self, jobs: Sequence[Job]) -> None:
        """The pose stage of every job."""
        self._run(self._part_tasks(poses.STAGE, jobs, poses.run_pose_part, poses.run_pose))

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
        sensor = VirtualSensor.mounted(tgt, mounting, stages, True).sensor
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
        keep = self._returns[key]
        return returns.ego_hole(keep) if cfg.return_model == "ego" else keep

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
        sensors = [VirtualSensor.mounted(tgt, mounting, pair.stages, c, keep) for c in variants]
        # 2. one graph: map and mesh -> raycast parts -> intensity parts -> virtual shards;
        # target and source shards (they need only the pose stage) alongside.
        tasks = self._sequence_tasks(aggregate.STAGE, all_src, aggregate.run_map)
        tasks += self._part_tasks(mesh.STAGE, all_src, mesh.run_mesh_part, mesh.run_mesh)
        params = asdict(pair.stages)
        shard_jobs = []
        for sensor in sensors:
            jobs = [j.with_virtual_sensor(sensor) for j in all_src]
            # Raycast in tasks of consecutive parts, so that a worker reuses its scenes; as many
            # tasks per sequence as it takes to keep every worker busy.
            per_job = -(-self.workers // max(len(jobs) * len(sensors), 1))
            tasks += self._part_tasks(
                raycast.STAGE,
                jobs,
                raycast.run_raycast_part,
                raycast.run_raycast,
                batch=(raycast.run_raycast_parts, per_job),
            )
            tasks += self._part_tasks(
                intensity.STAGE, jobs, intensity.run_intensity_part, intensity.run_intensity
            )
            shard_jobs += [
                shards.ShardJob(
                    "virtual",
                    split,
                    src,
                    tuple(j.with_virtual_sensor(sensor) for j in js),
                    cfg.run.shards_dir,
                    sensor.pose_corrected,
                    src.name,
                    tgt.name,
                    {
                        **params,
                        "virtual_sensor": sensor.sensor.to_dict(),
                        "mounting_estimate": mounting,
                    },
                )
                for split, js in src_jobs.items()
            ]
        shard_jobs += self._dataset_shard_jobs(
            tgt, tgt_jobs, "target", params, variants, src.name, tgt.name
        )
        shard_jobs += self._dataset_shard_jobs(
            src, src_jobs, "source", params, variants, src.name, ""
        )
        tasks += self._shard_tasks(shard_jobs)
        self._run(tasks)
        return self.report

    def _dataset_shard_jobs(
        self, dataset, jobs_by_split, role, params, variants, source_name, target_name
    ) -> list[shards.ShardJob]:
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

    def dataset_shards(
        self, name: str, roles: Sequence[str] = ("target", "source"), stages=None
    ) -> Report:
        """Target and/or source shard stores of one dataset (pose stage included).

        ``stages``: the stage parameters (a pair's, which may override the file's); default the
        file's.
        """
        ds = self.config.dataset(name)
        stages = self.config.stages if stages is None else stages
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
        self._run(self._shard_tasks(shard_jobs))
        return self.report


def virtual_sensor(
    pipeline: Pipeline, pair: PairConfig, pose_corrected: bool = True
) -> VirtualSensor:
    """The virtual sensor of a pair: the target's sensor as mounted for its virtual scans.

    Runs the target's pose stage when the mounting is estimated, and estimates the target's
    return model (``[raycast] return_model``), as ``Pipeline.virtual_scans`` does.
    """
    tgt = pipeline.config.dataset(pair.target)
    by_split = pipeline.jobs(tgt, pair.stages)
    jobs = [j for js in by_split.values() for j in js]
    mounting = None
    if _needs_mounting(pair.stages):
        pipeline.run_poses(jobs)
        mounting = pipeline.mounting(jobs)
    keep = pipeline.return_model(tgt, by_split, mounting, pair.stages)
    return VirtualSensor.mounted(tgt, mounting, pair.stages, pose_corrected, keep)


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
