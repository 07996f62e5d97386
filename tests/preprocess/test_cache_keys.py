"""Stage cache keys change with everything that changes a stage's output."""

from dataclasses import replace
from pathlib import Path

import pytest

from adaptlps.preprocess.config import DatasetConfig, StageConfigs
from adaptlps.preprocess.stages import aggregate, intensity, mesh, poses, raycast, shards
from adaptlps.preprocess.stages.job import Job, VirtualSensor
from adaptlps.shared.sensors import preset


def make_job(fmt="nuscenes", options=None, label_space="challenge16", n_scans=40):
    ds = DatasetConfig(
        "d",
        fmt,
        Path("/nowhere"),
        preset("hdl32"),
        {"train": "all"},
        dict(options or {}),
        label_space=label_space,
    )
    job = Job(ds, "seq", StageConfigs(), Path("/cache"), 25, "f" * 64, n_scans)
    return job.with_virtual_sensor(VirtualSensor("t", preset("hdl64")))


def keys(job):
    sj = shards.ShardJob("source", "train", job.dataset, (job,), Path("/shards"))
    return {
        "pose": poses.pose_spec(job).key,
        "map": aggregate.map_spec(job).key,
        "mesh": mesh.mesh_spec(job).key,
        "raycast": raycast.raycast_spec(job).key,
        "intensity": intensity.intensity_spec(job).key,
        "shards": shards.shard_spec(sj).key,
    }


@pytest.mark.parametrize(
    "changed",
    [
        make_job(options={"sweeps": 3}),
        make_job(options={"version": "v1.0-mini"}),
        make_job("pandaset", options={"lidar": 1}),
        make_job(label_space="sem13"),
        make_job("semantickitti"),
    ],
    ids=["nuscenes-sweeps", "nuscenes-version", "pandaset-lidar", "label-space", "format"],
)
def test_reader_options_and_label_space_change_every_key(changed):
    base = keys(make_job("pandaset" if "lidar" in changed.dataset.options else "nuscenes"))
    new = keys(changed)
    same = sorted(k for k in base if base[k] == new[k])
    assert not same, f"keys unchanged: {same}"


def test_toggling_sweeps_back_restores_the_keys():
    assert keys(make_job(options={"sweeps": 0})) == keys(make_job(options={"sweeps": 0}))
    assert keys(make_job(options={"sweeps": 0})) != keys(make_job(options={"sweeps": 5}))


def test_mesh_key_follows_the_scan_count():
    a, b = make_job(n_scans=40), make_job(n_scans=41)
    assert mesh.mesh_spec(a).key != mesh.mesh_spec(b).key


def test_source_sensor_changes_the_map_key():
    job = make_job()
    other = replace(job, dataset=replace(job.dataset, sensor=preset("hdl64")))
    assert aggregate.map_spec(job).key != aggregate.map_spec(other).key
