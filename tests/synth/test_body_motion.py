"""The ego body's motion in the synthetic world, and the pose stage undoing it on 2-D poses."""

import numpy as np
import pytest
import zarr

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.datasets import list_sequences, open_reader
from adaptlps.preprocess.runner import Pipeline
from adaptlps.preprocess.stages.poses import run_pose
from adaptlps.preprocess.synth.api import generate_dataset
from adaptlps.shared.geometry import transform
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.sensors import PRESETS

FRAMES = 10


@pytest.fixture(scope="module")
def nuscenes_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("body") / "nuscenes"
    generate_dataset(root, style="urban", sensor="hdl32", format="nuscenes", frames=FRAMES, seed=5)
    return root


def _up_angle_deg(A, B):
    return np.degrees(np.arccos(np.clip((A[:, :3, 2] * B[:, :3, 2]).sum(axis=1), -1.0, 1.0)))


def test_the_recording_sensor_tilts_with_the_body_and_ego_pose_does_not(nuscenes_root):
    gt = zarr.open_group(str(nuscenes_root / "groundtruth.zarr"), mode="r")
    T_level = gt["T_world_ego"][:] @ PRESETS["hdl32"].T_level_sensor()
    tilt = _up_angle_deg(gt["T_world_source"][:], T_level)
    # Pitch from braking, roll in curves, the road's wobble: tenths of a degree.
    assert 0.1 < tilt.mean() < 1.5 and tilt.max() < 3.0
    (seq,) = list_sequences("nuscenes", nuscenes_root)
    T_reader = np.stack([s.T_world_sensor for s in open_reader("nuscenes", nuscenes_root, seq)])
    np.testing.assert_allclose(T_reader, gt["T_dataset_world"][0] @ T_level, atol=1e-6)


def test_the_pose_stage_refines_2d_poses_towards_the_true_ones(nuscenes_root, tmp_path):
    cfg_path = tmp_path / "pipelines.toml"
    cfg_path.write_text(
        f"""
[run]
cache_dir = "{tmp_path / "cache"}"
shards_dir = "{tmp_path / "shards"}"
workers = 1
[datasets.nus]
format = "nuscenes"
root = "{nuscenes_root}"
sensor = "hdl32"
split = {{ train = "all" }}
[datasets.other]
format = "nuscenes"
root = "{nuscenes_root}"
sensor = "hdl32"
split = {{ train = "all" }}
[pairs.nus-to-other]
source = "nus"
target = "other"
"""
    )
    cfg = load_config(cfg_path)
    pair = cfg.pair("nus-to-other")
    (job,) = [j for js in Pipeline(cfg).jobs(cfg.dataset("nus"), pair.stages).values() for j in js]
    out = run_pose(job)
    assert out.attrs["stats"]["planar_poses_refined"]
    group = out.group
    T_refined, T_reader = group["T_world_sensor"][:], group["T_world_sensor_reader"][:]
    gt = zarr.open_group(str(nuscenes_root / "groundtruth.zarr"), mode="r")
    T_true = gt["T_dataset_world"][0] @ gt["T_world_source"][:]
    assert np.median(_up_angle_deg(T_refined, T_true)) < 0.5 * np.median(
        _up_angle_deg(T_reader, T_true)
    )
    # Where the static points land 20 m and more away: the static map's blur.
    (seq,) = list_sequences("nuscenes", nuscenes_root)
    err = {"reader": [], "refined": []}
    for i, scan in enumerate(open_reader("nuscenes", nuscenes_root, seq)):
        keep = ~CHALLENGE16.thing_mask()[scan.semantic] & (scan.semantic > 0)
        p = scan.points[keep]
        p = p[np.linalg.norm(p[:, :2], axis=1) > 20.0]
        truth = transform(T_true[i], p)
        for name, T in (("reader", T_reader), ("refined", T_refined)):
            err[name].append(np.linalg.norm(transform(T[i], p) - truth, axis=1))
    reader, refined = (np.median(np.concatenate(err[k])) for k in ("reader", "refined"))
    assert refined < 0.5 * reader
