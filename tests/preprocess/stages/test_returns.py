"""The target's return model: estimated from target scans, applied to virtual scans."""

import warnings
from pathlib import Path

import numpy as np
import pytest

from adaptlps.preprocess.stages.raycast import VirtualScan
from adaptlps.preprocess.stages.returns import (
    apply_return_model,
    column_bins,
    ego_hole,
    ground_rows,
    keep_probability,
    masks_of,
    return_counts,
)
from adaptlps.shared.sensors import preset

REAL_NUSCENES = (
    Path(__file__).resolve().parents[4]
    / "shared/data/real/nuscenes/samples/LIDAR_TOP"
    / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
)


def full_virtual(sensor):
    H, W = sensor.shape
    return VirtualScan(
        np.full((H, W), 10.0, np.float32),
        np.ones((H, W), bool),
        np.full((H, W), 11, np.uint8),
        np.full((H, W), 3, np.uint32),
        np.full((H, W), 0.2, np.float32),
        np.ones((H, W), np.uint8),
    )


def test_counts_and_keep_probability_known_answer():
    sensor = preset("hdl32")
    H, W = sensor.shape
    mask = np.ones((H, W), bool)
    mask[-1, : W // 4] = False  # the lowest ring blocked over a quarter (an ego body)
    mask[0, W // 2 :] = False  # the top ring: no surface behind (sky)
    counts = return_counts(mask, 4)
    assert counts.shape == (H, 4) and counts.sum() == mask.sum()
    keep = keep_probability(counts, 1, sensor, 4)
    np.testing.assert_allclose(keep[-1], [0, 1, 1, 1])
    np.testing.assert_allclose(keep[0], 1.0)  # above the horizon: the scene's misses
    assert ground_rows(sensor)[-1] and not ground_rows(sensor)[0]
    np.testing.assert_allclose(keep_probability(counts, 0, sensor, 4), 1.0)


def test_ego_hole_drops_only_the_blocked_bins():
    sensor = preset("hdl32")
    H, W = sensor.shape
    rng = np.random.default_rng(0)
    masks = rng.random((20, H, W)) < 0.6  # dark road: 60% of returns everywhere...
    masks[:, -1, : W // 4] = False  # ...but the ego body blocks the lowest ring's first quarter
    counts = sum(return_counts(m, 4) for m in masks)
    keep = keep_probability(counts, len(masks), sensor, 4)
    hole = ego_hole(keep)
    assert set(np.unique(hole)) == {0.0, 1.0}
    np.testing.assert_array_equal(hole[-1], [0, 1, 1, 1])
    assert hole[:-1].min() == 1.0  # partial returns are kept whole
    kept = apply_return_model(full_virtual(sensor), hole, seed=0, frame=3)
    assert not kept.mask[-1, : W // 4].any() and kept.mask[:-1].all()


def test_column_bins_are_equal_and_cover_the_image():
    b = column_bins(1024, 64)
    assert b[0] == 0 and b[-1] == 63 and np.all(np.bincount(b) == 16)
    assert column_bins(10, 64).max() == 9


def test_apply_is_seeded_and_drops_at_the_keep_rate():
    sensor = preset("hdl32")
    H, W = sensor.shape
    keep = np.ones((H, 8))
    keep[-1] = 0.25
    keep[-2, :4] = 0.0
    vs = full_virtual(sensor)
    a = apply_return_model(vs, keep, seed=3, frame=7)
    b = apply_return_model(vs, keep, seed=3, frame=7)
    c = apply_return_model(vs, keep, seed=3, frame=8)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert not np.array_equal(a.mask[-1], c.mask[-1])
    assert a.mask[-1].mean() == pytest.approx(0.25, abs=0.05)
    assert not a.mask[-2, : W // 2].any() and a.mask[-2, W // 2 :].all()
    assert a.mask[:-2].all()
    dropped = ~a.mask
    assert np.all(a.range_m[dropped] == 0) and np.all(a.semantic[dropped] == 0)
    assert np.all(a.instance[dropped] == 0) and np.all(a.hit_kind[dropped] == 0)
    assert vs.mask.all()  # the input is left alone


@pytest.mark.skipif(not REAL_NUSCENES.is_file(), reason="no real nuScenes keyframe")
def test_real_nuscenes_keyframe_lowest_rings():
    from adaptlps.preprocess.datasets.nuscenes import NuScenesReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scan = NuScenesReader.from_files(REAL_NUSCENES)[0]
    sensor = preset("hdl32")
    mask = next(iter(masks_of([scan], sensor)))
    fill = mask.mean(axis=1)[::-1]  # ring 0 (lowest) first
    assert fill[0] == pytest.approx(0.16, abs=0.03)  # the ego body and dark road
    keep = keep_probability(return_counts(mask, 64), 1, sensor, 64)
    out = apply_return_model(full_virtual(sensor), keep, 0, 0)
    virtual_fill = out.mask.mean(axis=1)[::-1]
    # The virtual scan now fills the lowest rings as the real keyframe does, not 100 %.
    np.testing.assert_allclose(virtual_fill[:8], fill[:8], atol=0.05)
    assert virtual_fill[:8].mean() < 0.7


def test_pipeline_estimates_the_target_model_and_can_switch_it_off(write_config):
    from adaptlps.preprocess.config import load_config
    from adaptlps.preprocess.runner import Pipeline, virtual_sensor
    from adaptlps.preprocess.stages.raycast import raycast_spec

    keys, targets = {}, {}
    for mode in ("estimated", "ego", "off"):
        cfg = load_config(
            write_config(f'[raycast]\nreturn_model = "{mode}"\n', name=f"{mode}.toml")
        )
        p = Pipeline(cfg, progress=False)
        pair = cfg.pair()
        targets[mode] = virtual_sensor(p, pair)
        job = p.jobs(cfg.dataset("a"), pair.stages)["train"][0].with_virtual_sensor(targets[mode])
        keys[mode] = raycast_spec(job).key
    keep = np.asarray(targets["estimated"].return_keep)
    assert keep.shape == (32, 64) and np.all((keep >= 0) & (keep <= 1))
    assert targets["off"].return_keep is None
    assert len(set(keys.values())) == 3
    ego = np.asarray(targets["ego"].return_keep)
    np.testing.assert_array_equal(ego, np.where(keep < 0.05, 0.0, 1.0))
