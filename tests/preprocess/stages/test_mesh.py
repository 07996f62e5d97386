import numpy as np
import pytest

from adaptlps.preprocess.config import MeshConfig
from adaptlps.preprocess.stages.mesh import densify, mesh_instances


def grid_face(centre, size, n=20, range_axis=0):
    """Points on a planar square facing the sensor (a vehicle's side), on an angular grid."""
    u, v = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    p = np.zeros((n * n, 3))
    p[:, range_axis] = centre[range_axis]
    others = [k for k in range(3) if k != range_axis]
    p[:, others[0]] = centre[others[0]] + u.ravel()
    p[:, others[1]] = centre[others[1]] + v.ravel()
    return p.astype(np.float32)


def labelled(*parts):
    pts = np.concatenate([p for p, _, _ in parts])
    sem = np.concatenate([np.full(len(p), s, np.uint8) for p, s, _ in parts])
    inst = np.concatenate([np.full(len(p), i, np.uint32) for p, _, i in parts])
    return pts, np.full(len(pts), 0.5, np.float32), sem, inst


def test_a_face_is_meshed_without_holes():
    pts, inten, sem, inst = labelled((grid_face([10, 0, 0], 2.0), 4, 1))
    m = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), MeshConfig())
    # A 20x20 grid triangulates into 2 * 19 * 19 triangles covering the whole square.
    assert len(m.triangles) == 2 * 19 * 19
    c = m.triangle_vertices().astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1).sum()
    assert area == pytest.approx(4.0, rel=1e-3)
    assert set(m.semantic.tolist()) == {4} and set(m.instance.tolist()) == {1}


def test_depth_gaps_are_not_bridged():
    # One instance made of two faces 3 m apart in depth, side by side in angle.
    near = grid_face([10, -1.2, 0], 2.0)
    far = grid_face([13, 1.3, 0], 2.0)
    pts, inten, sem, inst = labelled((near, 4, 1), (far, 4, 1))
    m = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), MeshConfig())
    r = np.linalg.norm(m.triangle_vertices(), axis=2)
    assert np.all(r.max(axis=1) - r.min(axis=1) < 1.0)  # no triangle spans the 3 m gap
    assert len(m.triangles) >= 2 * (2 * 19 * 19) * 0.98


def test_instances_are_meshed_separately_and_static_points_ignored():
    a = grid_face([10, -3, 0], 1.0, n=10)
    b = grid_face([10, 3, 0], 1.0, n=10)
    s = grid_face([20, 0, 0], 4.0, n=10)
    pts, inten, sem, inst = labelled((a, 4, 1), (b, 7, 2), (s, 15, 0))
    dyn = inst > 0
    m = mesh_instances(pts, inten, sem, inst, dyn, MeshConfig())
    assert set(m.instance.tolist()) == {1, 2}
    assert set(m.semantic[m.instance == 2].tolist()) == {7}
    # No triangle mixes the two instances' vertices.
    v_inst = np.zeros(len(m.vertices), np.int64)
    v_inst[m.triangles.ravel()] = np.repeat(m.instance, 3)
    assert np.all(v_inst[m.triangles] == m.instance[:, None])


def test_object_behind_the_sensor_is_not_split_at_azimuth_pi():
    face = grid_face([-10, 0, 0], 2.0)  # straddles azimuth +-pi
    pts, inten, sem, inst = labelled((face, 4, 1))
    m = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), MeshConfig())
    assert len(m.triangles) == 2 * 19 * 19


def test_degenerate_and_tiny_instances():
    line = np.c_[np.full(10, 10.0), np.linspace(-1, 1, 10), np.zeros(10)].astype(np.float32)
    pts, inten, sem, inst = labelled((line, 4, 1), (grid_face([5, 0, 0], 1.0, n=1), 4, 2))
    m = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), MeshConfig())
    assert len(m.triangles) == 0 and len(m.vertices) == 0
    empty = mesh_instances(pts[:0], inten[:0], sem[:0], inst[:0], np.zeros(0, bool), MeshConfig())
    assert len(empty.triangles) == 0


def test_densify_is_uniform_and_interpolates_intensity():
    verts = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    inten = np.array([0.0, 1.0, 1.0, 0.0], np.float32)  # intensity = x / 2
    s, si, tri_of = densify(verts, tris, inten, 500.0, seed=1)
    assert len(s) == pytest.approx(4 * 500, rel=0.05)
    assert np.all((s[:, :2] >= 0) & (s[:, :2] <= 2)) and np.allclose(s[:, 2], 0)
    assert np.allclose(si, s[:, 0] / 2, atol=1e-5)
    # Both halves of the square get about half the samples.
    assert abs((tri_of == 0).mean() - 0.5) < 0.05


def test_large_instances_are_subsampled_deterministically():
    pts, inten, sem, inst = labelled((grid_face([10, 0, 0], 2.0, n=60), 4, 1))
    cfg = MeshConfig(max_instance_points=500)
    a = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), cfg, frame=3)
    b = mesh_instances(pts, inten, sem, inst, np.ones(len(pts), bool), cfg, frame=3)
    assert len(a.vertices) == 500 and np.array_equal(a.triangles, b.triangles)
