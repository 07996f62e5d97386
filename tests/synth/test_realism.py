"""Realism of the generated datasets, measured through the real readers and estimators."""

from pathlib import Path

import numpy as np
import pytest

from adaptlps.preprocess.datasets import list_sequences, open_reader
from adaptlps.preprocess.synth.api import generate_dataset
from adaptlps.preprocess.synth.classes import FINE, FINE_CLASSES
from adaptlps.preprocess.synth.lidar import EgoBody, material_spread_table
from adaptlps.shared.estimation import beam_elevations_from_rings, count_beams, fit_road_plane
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.sensors import PRESETS

from .conftest import TINY

# Points per sweep of the real sensors (SPEC-datasets.md 1.1): HDL-64E ~120k (KITTI seq 00:
# 124,668), HDL-32E 25-35k valid returns of 34,688 slots, Pandar64 ~106k (PandaSet 002/00).
REAL_POINTS = {"hdl64": 120_000, "hdl32": 30_000, "pandar64": 106_000}
NAMES = CHALLENGE16.names


def _valid(scan, sensor):
    r = np.linalg.norm(scan.points, axis=1)
    return r >= max(PRESETS[sensor].min_range_m, 0.5)


def check_dataset(root, fmt, sensor, min_thing_classes=3, strict=True):
    seqs = list_sequences(fmt, root)
    hist = np.zeros(CHALLENGE16.num_classes)
    ref = REAL_POINTS[sensor]
    for seq in seqs:
        things = np.zeros(CHALLENGE16.num_classes)
        counts_seq, heights = [], []
        for scan in open_reader(fmt, root, seq, require_poses=True):
            ok = _valid(scan, sensor)
            n = int(ok.sum())
            counts_seq.append(n)
            assert abs(n - ref) <= 0.3 * ref, (seq, scan.frame, n)  # every scan within 30 %
            plane = fit_road_plane(scan.points[ok])
            assert plane.ok
            heights.append(plane.height_m)
            if fmt == "semantickitti":
                assert count_beams(scan.points) == 64  # by unfolding the stored ring order
            if fmt == "nuscenes":
                assert count_beams(scan.points, scan.ring) == 32
                el = beam_elevations_from_rings(scan.points, scan.ring)
                np.testing.assert_allclose(el, PRESETS["hdl32"].elevations_deg[::-1], atol=0.05)
            counts = np.bincount(scan.semantic[ok], minlength=CHALLENGE16.num_classes)
            hist += counts
            things += counts * CHALLENGE16.thing_mask()
        assert abs(np.mean(counts_seq) - ref) <= 0.2 * ref, (seq, counts_seq)  # mean within 20 %
        # The mounting height, as `adaptlps-preprocess info` reports it (median over the scans),
        # within 5 cm; single scans within 8 cm (a curb right beside the sensor can tilt the
        # RANSAC plane of shared.estimation by a few centimetres).
        h = PRESETS[sensor].mounting_height_m
        assert np.median(heights) == pytest.approx(h, abs=0.05), (seq, heights)
        assert np.abs(np.asarray(heights) - h).max() < 0.08, (seq, heights)
        # things appear in every sequence, several classes of them
        assert (things >= 20).sum() >= min_thing_classes, (
            seq,
            {NAMES[i]: int(c) for i, c in enumerate(things) if c},
        )
    share = hist / hist[1:].sum()
    top = [NAMES[i] for i in np.argsort(-share)]
    shares = dict(zip(top, share[np.argsort(-share)].round(3), strict=True))
    # Road and buildings dominate (Pandar64 in a city sees more facade than road, as in
    # PandaSet), vegetation is there, and stuff outweighs things by far.
    assert "driveable_surface" in top[:4], shares
    big3 = share[[CHALLENGE16.index(n) for n in ("driveable_surface", "manmade", "vegetation")]]
    assert big3.sum() >= 0.4 and big3[1:].sum() >= 0.08, shares
    assert share[list(CHALLENGE16.stuff)].sum() >= 0.65, shares
    if strict:  # statistics of several worlds (two frames of one world may sit at a crossing)
        assert "manmade" in top[:4] and big3[2] >= 0.02, shares
    return share


@pytest.mark.parametrize("fmt", list(TINY))
def test_tiny_datasets_are_realistic(tiny, fmt):
    check_dataset(tiny(fmt), fmt, TINY[fmt][1], strict=False)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", list(TINY))
def test_bigger_datasets_are_realistic(tmp_path, fmt):
    style, sensor, seed = TINY[fmt]
    root = tmp_path / fmt
    generate_dataset(
        root, style, sensor, fmt, sequences=3, frames=8, seed=seed + 100, groundtruth=False
    )
    check_dataset(root, fmt, sensor, min_thing_classes=4)


@pytest.mark.slow
def test_styles_differ_in_the_scans(tmp_path):
    # The same sensor in both styles: the city is greyer, the suburb greener.
    shares = {}
    for style in ("suburban", "urban"):
        root = tmp_path / style
        generate_dataset(
            root, style, "hdl32", "nuscenes", sequences=2, frames=4, seed=5, groundtruth=False
        )
        shares[style] = check_dataset(root, "nuscenes", "hdl32")
    veg, man = CHALLENGE16.index("vegetation"), CHALLENGE16.index("manmade")
    assert shares["suburban"][veg] > 1.3 * shares["urban"][veg]
    assert shares["urban"][man] > shares["suburban"][man]


# --- the ego body and the intensity spread, against the real fixtures -----------------------------

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
NUSC_KEYFRAME = (
    REAL / "nuscenes/samples/LIDAR_TOP"
    / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
)  # fmt: skip


def _scans(fmt, root):
    return [s for seq in list_sequences(fmt, root) for s in open_reader(fmt, root, seq)]


def _ring_fill(scans, sensor, columns):
    s = PRESETS[sensor]
    fill = np.zeros(s.height)
    for scan in scans:
        r = np.linalg.norm(scan.points, axis=1)
        ok = (r >= s.min_range_m) & (r <= s.max_range_m)
        fill += np.bincount(scan.ring[ok], minlength=s.height)[: s.height] / columns
    return fill / len(scans)  # ring 0 (lowest) first


def _intensity_std(scans, sensor):
    s = PRESETS[sensor]
    vals = []
    for scan in scans:
        r = np.linalg.norm(scan.points, axis=1)
        vals.append(scan.intensity[(r >= s.min_range_m) & (r <= s.max_range_m)])
    v = np.concatenate(vals)
    return float(v.mean()), float(v.std())


def test_ego_body_blocks_the_rays_that_meet_it():
    body = EgoBody(front_m=1.0, back_m=1.0, half_width_m=0.8, drop_m=0.5)
    d = np.array(
        [[0, 0, -1], [1, 0, 0], [np.cos(-0.3), 0, np.sin(-0.3)], [0, np.cos(-1.2), np.sin(-1.2)]],
        np.float32,
    )
    t = body.entry_distance(d, 1.8)
    assert t[0] == pytest.approx(0.5)  # straight down onto the roof
    assert np.isinf(t[1])  # level: above the roof
    assert np.isinf(t[2])  # -17 deg forward reaches the roof's depth 1.6 m ahead: past it
    assert t[3] == pytest.approx(0.5 / np.sin(1.2), rel=1e-5)  # steeply down to the side


def test_nuscenes_style_low_rings_are_blocked_like_the_real_keyframe(tiny):
    scans = _scans("nuscenes", tiny("nuscenes"))
    fill = _ring_fill(scans, "hdl32", 1084)
    # Real keyframe: rings 0-7 filled 0.18, 0.29, 0.40, 0.48, 0.52, 0.61, 0.69, 0.85 (the ego
    # body and dark road); without the body the synthetic rings were 0.83-0.89 (issue 14: 95 %).
    assert fill[0] < 0.3 and fill[:4].mean() < 0.5, fill[:8].round(2)
    assert np.all(np.diff(fill[:8]) > -0.05), fill[:8].round(2)  # opens up ring by ring
    assert fill[8:20].mean() > 0.8, fill[8:20].round(2)  # rings that clear the body


@pytest.mark.parametrize(
    "fmt, sensor, real_std",
    [("nuscenes", "hdl32", 0.080), ("semantickitti", "hdl64", 0.148)],
)
def test_intensity_spread_matches_the_real_scans(tiny, fmt, sensor, real_std):
    # Real: nuScenes keyframe std 0.080 (returns within 2.5-100 m), SemanticKITTI seq 00 frame 0
    # std 0.148; the world without a material spread had half of it (0.034, 0.088).
    if fmt == "nuscenes" and NUSC_KEYFRAME.is_file():
        from adaptlps.preprocess.datasets.nuscenes import NuScenesReader

        with pytest.warns(UserWarning):
            real_std = _intensity_std([NuScenesReader.from_files(NUSC_KEYFRAME)[0]], sensor)[1]
    mean, std = _intensity_std(_scans(fmt, tiny(fmt)), sensor)
    assert std == pytest.approx(real_std, rel=0.25), (mean, std)


def test_material_spread_is_mean_preserving_and_only_in_recorded_scans():
    table = material_spread_table(1.0)
    assert table.shape == (len(FINE_CLASSES),) and np.all(table > 0)
    assert np.all(material_spread_table(0.0) == 0)
    sd = float(table[FINE["road"]])
    z = np.random.default_rng(0).standard_normal(200_000)
    assert np.exp(sd * z - 0.5 * sd * sd).mean() == pytest.approx(1.0, abs=0.01)
