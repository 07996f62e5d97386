import math

import numpy as np
import pytest

from adaptlps.preprocess.synth.api import resolve_sensor
from adaptlps.preprocess.synth.classes import FINE
from adaptlps.preprocess.synth.lidar import (
    IntensityModel,
    SceneCaster,
    detection_probability,
    lidar_spec,
    sensor_pose,
    simulate_pair,
    simulate_scan,
)
from adaptlps.preprocess.synth.primitives import Mesh, MeshBuilder, box, empty_mesh
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.sensors import PRESETS, SensorModel, uniform_elevations


class PlaneWorld:
    """A road plane z = 0 (object 0) and optionally a moving box (object 1) at x = 10."""

    def __init__(self, reflectivity=0.9, with_box=False):
        V = np.array(
            [[-500.0, -500.0, 0.0], [500.0, -500.0, 0.0], [500.0, 500.0, 0.0], [-500.0, 500.0, 0.0]]
        )
        F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        self.static_mesh = Mesh(
            V, F, np.full(2, FINE["road"], np.uint8), np.full(2, reflectivity, np.float32)
        )
        self.static_face_object = np.zeros(2, np.int32)
        self.with_box = with_box

    def dynamic_mesh(self, t, centre=None, radius_m=None):
        if not self.with_box:
            return empty_mesh(), np.zeros(0, np.int32)
        b = MeshBuilder()
        b.add(box(2.0, 4.0, 2.0, 0.0, 10.0 + t), FINE["car"], 0.5)  # moves +x at 1 m/s
        m = b.build()
        return m, np.ones(m.n_faces, np.int32)


def _sensor(h=1.8, noise=0.02):
    return SensorModel(
        "test", uniform_elevations(5.0, -25.0, 16), 256, 0.5, 80.0, h, range_noise_m=noise
    )


def test_ideal_plane_ranges_are_exact():
    spec = lidar_spec(_sensor(), azimuth_steps=360)
    caster = SceneCaster(PlaneWorld())
    caster.set_time(0.0)
    scan = simulate_scan(caster, spec, sensor_pose(spec.sensor, np.eye(4)), None)
    el = spec.sensor.elevations_rad()
    expected = np.where(el < 0, 1.8 / np.sin(-np.minimum(el, -1e-9)), 0.0)
    expected = np.where(expected <= 80.0, expected, 0.0)
    np.testing.assert_allclose(
        scan.range_m, np.broadcast_to(expected[:, None], scan.range_m.shape), rtol=1e-5, atol=1e-4
    )
    assert (scan.valid == (expected > 0)[:, None]).all()  # above the horizon: no return
    # points lie on the plane, in the sensor frame 1.8 m above it
    np.testing.assert_allclose(scan.points[scan.valid][:, 2], -1.8, atol=1e-4)
    assert (scan.fine[scan.valid] == FINE["road"]).all() and (scan.obj[scan.valid] == 0).all()
    assert (scan.fine[~scan.valid] == 0).all() and (scan.obj[~scan.valid] == -1).all()


def test_tilt_and_height_move_the_rays():
    s = _sensor().with_(pitch_deg=5.0)
    T = sensor_pose(s, np.eye(4))
    assert T[2, 3] == pytest.approx(1.8)
    # pitch > 0 tilts the x axis down: the forward ray then points below the horizon
    assert (T[:3, :3] @ [1.0, 0.0, 0.0])[2] < 0


def test_recorded_noise_and_drop():
    # No material spread: on this saturating target it would clip (its own test is in
    # test_realism.py).
    spec = lidar_spec(_sensor(noise=0.05), azimuth_steps=720, random_drop=0.1, material_spread=0.0)
    caster = SceneCaster(PlaneWorld(reflectivity=5.0))  # bright: weak-return drop negligible
    caster.set_time(0.0)
    ideal, rec = simulate_pair(
        caster, spec, sensor_pose(spec.sensor, np.eye(4)), np.random.default_rng(0)
    )
    both = ideal.valid & rec.valid
    err = rec.range_m[both] - ideal.range_m[both]
    assert abs(err.std() - 0.05) < 0.005 and abs(err.mean()) < 0.005
    kept = rec.valid.sum() / ideal.valid.sum()
    assert 0.8 < kept < 0.95  # 10 % random drop (plus a few grazing far rays)
    # intensities: quantised to the sensor's step (a float sensor like KITTI's: 0.01)
    q = rec.intensity[rec.valid] / spec.intensity.step
    np.testing.assert_allclose(q, np.round(q), atol=1e-3)
    assert rec.intensity[both].mean() == pytest.approx(ideal.intensity[both].mean(), rel=0.05)


def test_dark_far_targets_are_dropped():
    spec = lidar_spec(_sensor(), azimuth_steps=360)
    caster = SceneCaster(PlaneWorld(reflectivity=0.02))
    caster.set_time(0.0)
    rec = simulate_scan(caster, spec, sensor_pose(spec.sensor, np.eye(4)), np.random.default_rng(1))
    ideal = simulate_scan(caster, spec, sensor_pose(spec.sensor, np.eye(4)), None)
    far, near = ideal.range_m > 30, ideal.valid & (ideal.range_m < 8)
    assert far.any() and rec.valid[far].mean() < 0.01
    assert rec.valid[near].mean() > 0.8


def test_detection_probability_known_values():
    spec = lidar_spec(_sensor(), range_at_10pct_m=50.0, grazing_cos=0.02)
    p = detection_probability(
        np.array([0.1, 0.1, 0.8, 0.1]), np.ones(4), np.array([50.0, 100.0, 100.0, 10.0]), spec
    )
    assert p[0] == pytest.approx(0.5, abs=1e-3)  # R10 is the 50 % range of a 10 % target
    assert p[1] < p[0] < p[3] and p[2] > p[1]
    assert (
        detection_probability(np.array([0.9]), np.array([0.001]), np.array([10.0]), spec)[0] == 0.0
    )


def test_intensity_model():
    m = IntensityModel(0.5, 30.0, 2.0, 0.6, 0.7, 0.0, 0.01)
    a = m(
        np.array([0.1, 0.5, 0.5, 0.5]),
        np.array([1.0, 1.0, 0.2, 1.0]),
        np.array([10.0, 10.0, 10.0, 60.0]),
    )
    assert a[1] > a[0] and a[1] > a[2] and a[1] > a[3]
    assert (a >= 0).all() and (a <= 1).all()
    np.testing.assert_allclose(a * 100, np.round(a * 100), atol=1e-4)


def test_moving_object_nearer_than_static_wins():
    spec = lidar_spec(_sensor(), azimuth_steps=360)
    caster = SceneCaster(PlaneWorld(with_box=True))
    caster.set_time(0.0)
    s0 = simulate_scan(caster, spec, sensor_pose(spec.sensor, np.eye(4)), None)
    car = s0.fine == FINE["car"]
    assert car.any() and (s0.obj[car] == 1).all()
    x = s0.points[car][:, 0]
    assert x.min() == pytest.approx(9.0, abs=0.01)  # the box's rear face at x = 10 - 1
    caster.set_time(2.0)
    s2 = simulate_scan(caster, spec, sensor_pose(spec.sensor, np.eye(4)), None)
    assert s2.points[s2.fine == FINE["car"]][:, 0].min() == pytest.approx(11.0, abs=0.01)


def test_native_specs_of_the_presets():
    assert lidar_spec(PRESETS["hdl64"]).shape == (64, 2000)
    assert lidar_spec(PRESETS["hdl32"]).shape == (32, 1084)
    spec = lidar_spec(PRESETS["pandar64"])
    assert spec.shape == (64, 1800)
    d = spec.ray_directions()
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    # per-channel azimuth offsets: channel 9 (row 8) leads channel 10 (row 9) by 10.4 deg
    az = np.degrees(np.arctan2(d[:, 0, 1], d[:, 0, 0]))
    assert az[8] - az[9] == pytest.approx(5.208 + 5.208, abs=1e-3)
    el = np.degrees(np.arcsin(d[:, 0, 2]))
    np.testing.assert_allclose(el, PRESETS["pandar64"].elevations_deg, atol=1e-4)


def test_custom_sensor_from_toml(custom_sensor_toml):
    spec = resolve_sensor(custom_sensor_toml)
    assert spec.sensor.name == "vlp16" and spec.sensor.height == 16
    assert spec.azimuth_steps == 900 and spec.random_drop == 0.02
    assert spec.intensity.step == pytest.approx(1 / 255)  # an 8-bit sensor


def test_bad_simulation_keys(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("beams = 4\nfov_up_deg = 2.0\nfov_down_deg = -2.0\n[synth]\nwarp_drive = 1\n")
    with pytest.raises(ConfigError, match="warp_drive"):
        resolve_sensor(bad)
    with pytest.raises(ConfigError):
        lidar_spec(PRESETS["hdl32"], azimuth_steps=2)
    assert math.isfinite(lidar_spec(PRESETS["hdl32"]).range_at_10pct_m)
