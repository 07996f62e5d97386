"""The stage graph is declared once (``STAGE`` per stage module), and the cache keys follow it."""

from dataclasses import replace
from pathlib import Path

import pytest

from adaptlps.preprocess.config import DatasetConfig, StageConfigs
from adaptlps.preprocess.runner import STAGES, task_key
from adaptlps.preprocess.stages import intensity, mesh, raycast, shards
from adaptlps.preprocess.stages.graph import PART, Stage, ancestors, topological
from adaptlps.preprocess.stages.job import Job, VirtualSensor
from adaptlps.shared.sensors import preset

# A field per stage config that only that stage reads.
OWN_FIELD = {
    "pose": ("distance_threshold_m", 0.12),
    "map": ("voxel_m", 0.2),
    "mesh": ("max_edge_m", 0.5),
    "raycast": ("surfel_scale", 0.7),
    "intensity": ("k", 4),
    "shards": ("scans_per_chunk", 2),
}
BY_NAME = {s.name: s for s in STAGES}


def make_job(stages: StageConfigs | None = None) -> Job:
    ds = DatasetConfig("d", "nuscenes", Path("/nowhere"), preset("hdl32"), {"train": "all"})
    job = Job(ds, "seq", stages or StageConfigs(), Path("/cache"), 25, "f" * 64, 40)
    return job.with_virtual_sensor(VirtualSensor("t", preset("hdl64")))


def keys(stages: StageConfigs) -> dict[str, str]:
    """Every stage's key; the shard stores as a virtual and as a source store."""
    job = make_job(stages)
    out = {s.name: s.spec(job).key for s in STAGES if s.parameters is not None}
    for role, j in (("virtual", job), ("source", replace(job, virtual_sensor=None))):
        sj = shards.ShardJob(role, "train", job.dataset, (j,), Path("/shards"))
        out[f"shards/{role}"] = shards.shard_spec(sj).key
    return out


def test_every_scheduled_stage_comes_after_its_upstream_stages():
    assert [s.name for s in STAGES] == ["pose", "map", "mesh", "raycast", "intensity", "shards"]
    assert topological(STAGES) == list(STAGES)
    seen = set()
    for s in STAGES:
        assert {u.name for u in s.upstream} <= seen, s.name
        assert all(u in STAGES for u in s.upstream)
        seen.add(s.name)


def test_a_cycle_or_a_name_clash_is_refused():
    a = Stage("a", 1)
    b = Stage("b", 1, upstream=(a,))
    object.__setattr__(a, "upstream", (b,))  # only possible by force: descriptors are frozen
    with pytest.raises(ValueError, match="cycle"):
        topological([b])
    with pytest.raises(ValueError, match="two different stages"):
        topological([Stage("x", 1), Stage("x", 2)])


def test_part_upstream_must_be_a_per_part_upstream_stage():
    p = Stage("p", 1, granularity=PART)
    with pytest.raises(ValueError, match="part_upstream"):
        Stage("q", 1, granularity=PART, part_upstream=(p,))  # not in upstream
    with pytest.raises(ValueError, match="part_upstream"):
        Stage("q", 1, upstream=(p,), part_upstream=(p,))  # q itself is per sequence
    assert intensity.STAGE.part_upstream == (raycast.STAGE,)


def test_a_cache_key_names_exactly_its_declared_upstream_stages():
    job = make_job()
    for s in STAGES:
        if s.parameters is None:
            continue
        expected = {u.name for u in s.upstream} | ({"data"} if s.reads_data else set())
        assert set(s.spec(job).inputs) == expected, s.name
        assert s.spec(job).stage == s.name + ("@t" if s.per_target else "")


@pytest.mark.parametrize("changed", sorted(OWN_FIELD))
def test_a_stage_change_changes_exactly_the_keys_downstream_of_it(changed):
    base = keys(StageConfigs())
    name, value = OWN_FIELD[changed]
    cfg = getattr(StageConfigs(), changed)
    assert getattr(cfg, name) != value
    new = keys(replace(StageConfigs(), **{changed: replace(cfg, **{name: value})}))

    def depends_on(stage: Stage, virtual: bool = True) -> set[str]:
        # A job without a virtual sensor (a source store) reads no per-target stage.
        ups = [u for u in stage.upstream if virtual or not u.per_target]
        return {stage.name} | {a for u in ups for a in {u.name} | ancestors(u)}

    expected = {s.name: changed in depends_on(s) for s in STAGES if s.parameters is not None}
    expected["shards/virtual"] = changed in depends_on(shards.STAGE)
    expected["shards/source"] = changed in depends_on(shards.STAGE, virtual=False)
    assert {k: base[k] != new[k] for k in base} == expected


def test_task_keys_name_stage_target_sequence_and_part():
    job = make_job()
    assert task_key(mesh.STAGE, job) == "mesh:d/seq"
    assert task_key(raycast.STAGE, job, 25) == "raycast@t:d/seq:25"
    sj = shards.ShardJob("virtual", "train", job.dataset, (job,), Path("/shards"), True, "d", "t")
    assert task_key(shards.STAGE, sj) == f"shards:{sj.path}"
    assert BY_NAME["raycast"] is raycast.STAGE
