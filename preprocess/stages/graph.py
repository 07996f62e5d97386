"""The stage graph, declared once: a ``Stage`` descriptor in every stage module.

Each stage module (``poses``, ``aggregate``, ``mesh``, ``raycast``, ``intensity``, ``shards``)
declares ``STAGE = Stage(...)``: its name, its version, the stages whose outputs it reads
(``upstream``), whether it is computed per part (a scan range, ``Job.parts()``), per sequence or
per split, and whether it depends on the virtual sensor (``per_target``). Both places that need
the graph derive it from these descriptors, so they cannot disagree:

- the cache key: ``Stage.spec(job)`` takes the upstream stages' keys as its inputs
  (``adaptlps.preprocess.cache``), so changing a stage recomputes exactly what lies downstream;
- the runner's task graph: its task keys and each task's dependencies
  (``adaptlps.preprocess.runner``).

The graph is acyclic by construction: ``upstream`` holds descriptors that already exist.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from adaptlps.preprocess.cache import StageSpec

if TYPE_CHECKING:
    from adaptlps.preprocess.stages.job import Job

PART, SEQUENCE, SPLIT = "part", "sequence", "split"


@dataclass(frozen=True)
class Stage:
    """What the pipeline knows about a stage: its place in the graph and its cache identity.

    Attributes:
        name: the stage's name: its store ``<name>[@target].zarr``, progress bar and report.
        version: enters the cache key; bump it when the stage's outputs change.
        upstream: the stages it reads; their cache keys are its inputs (named by stage).
        granularity: ``PART``: one task per part, then the parts are assembled into the stage's
            store; ``SEQUENCE``: one task per sequence; ``SPLIT``: one store per split (shards).
        per_target: depends on the virtual sensor (a store per target: ``raycast@nuscenes``).
        reads_data: the sequence's scans are an input too (the ``data`` key: the files'
            fingerprint and how they are read).
        part_upstream: the upstream stages it reads part by part: a part starts as soon as the
            same part upstream is done, and that upstream stage is assembled (its parts linked
            into its root arrays) only after the parts that read it. The other upstream stages
            are read assembled.
        parameters: ``parameters(job)``: the stage's own part of its key (its config and what
            else changes its output). None for stages that build their spec themselves (the
            shard stores, one per split and role).
    """

    name: str
    version: int
    upstream: tuple[Stage, ...] = ()
    granularity: str = SEQUENCE
    per_target: bool = False
    reads_data: bool = True
    part_upstream: tuple[Stage, ...] = ()
    parameters: Callable[[Job], dict] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        if self.granularity not in (PART, SEQUENCE, SPLIT):
            raise ValueError(f"stage {self.name}: unknown granularity {self.granularity!r}")
        for up in self.part_upstream:
            if up not in self.upstream or up.granularity != PART or self.granularity != PART:
                raise ValueError(
                    f"stage {self.name}: part_upstream {up.name} must be a per-part upstream "
                    "stage of a per-part stage"
                )

    def store_name(self, job: Job) -> str:
        """The stage's name for a job: ``raycast@nuscenes`` for per-target stages."""
        return self.name + job.require_virtual_sensor().suffix if self.per_target else self.name

    def inputs(self, job: Job) -> dict[str, str]:
        """The cache key's inputs: the data key (if read) and every upstream stage's key."""
        out = {"data": job.data_key} if self.reads_data else {}
        return out | {up.name: up.spec(job).key for up in self.upstream}

    def spec(self, job: Job) -> StageSpec:
        """The stage's cache spec for a sequence, ``cache/<dataset>/<sequence>/<name>.zarr``."""
        if self.parameters is None:
            raise TypeError(f"stage {self.name} builds its own spec")
        name = self.store_name(job)
        return StageSpec(job.path(name), name, self.version, self.parameters(job), self.inputs(job))


def ancestors(stage: Stage) -> set[str]:
    """The names of every stage ``stage`` depends on, directly or not."""
    out: set[str] = set()
    todo = list(stage.upstream)
    while todo:
        up = todo.pop()
        if up.name not in out:
            out.add(up.name)
            todo += up.upstream
    return out


def topological(stages: Iterable[Stage]) -> list[Stage]:
    """The stages, each after all its upstream stages (given ones first, in their order).

    Raises:
        ValueError: two stages share a name, or the graph has a cycle (a stage upstream of
            itself: only possible by replacing a descriptor's ``upstream`` after the fact).
    """
    order: list[Stage] = []
    seen: dict[str, Stage] = {}
    done: set[str] = set()

    def visit(s: Stage, path: tuple[str, ...]) -> None:
        if seen.setdefault(s.name, s) != s:
            raise ValueError(f"two different stages are named {s.name}")
        if s.name in done:
            return
        if s.name in path:
            raise ValueError(f"stage graph has a cycle: {' -> '.join((*path, s.name))}")
        for up in s.upstream:
            visit(up, (*path, s.name))
        done.add(s.name)
        order.append(s)

    for s in stages:
        visit(s, ())
    return order
