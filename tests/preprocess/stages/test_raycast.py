import numpy as np
import pytest

from adaptlps.preprocess.config import RaycastConfig
from adaptlps.preprocess.stages.aggregate import MapTile
from adaptlps.preprocess.stages.mesh import DynamicMeshes
from adaptlps.preprocess.stages.raycast import (
    SceneCache,
    StaticScene,
    build_scene,
    raycast_scan,
    surfel_mesh,
)
from adaptlps.shared.sensors import preset, sensor_from_table

BACKENDS = ["embree", "open3d", "embreex"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_ray_hits_a_triangle_at_exact_t_and_misses(backend):
    tri = np.array([[2.0, -1.0, -1.0], [2.0, 1.0, -1.0], [2.0, 0.0, 1.0]], np.float32)
    scene = build_scene(tri, np.array([[0, 1, 2]]), backend)
    o = np.zeros((2, 3), np.float32)
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    t, prim, _ = scene.cast(o, d)
    assert t[0] == pytest.approx(2.0, abs=1e-6) and prim[0] == 0
    assert np.isinf(t[1]) and prim[1] == -1


def plane_tile(z=-1.7, step=0.1, extent=30.0, label=11):
    g = np.arange(-extent, extent, step) + step / 2
    x, y = np.meshgrid(g, g)
    pts = np.c_[x.ravel(), y.ravel(), np.full(x.size, z)].astype(np.float32)
    n = len(pts)
    normal = np.tile(np.array([0, 0, 1], np.float32), (n, 1))
    return MapTile(
        (0, 0),
        pts,
        normal,
        np.full(n, 0.3, np.float32),
        np.full(n, label, np.uint8),
        np.zeros(n, np.uint32),
        np.ones(n, np.uint32),
        np.full(n, step, np.float32),
    )


def test_surfels_are_squares_on_the_plane():
    v, f = surfel_mesh(
        np.zeros((1, 3), np.float32),
        np.array([[0, 0, 1.0]], np.float32),
        np.array([0.5], np.float32),
    )
    assert v.shape == (4, 3) and f.shape == (2, 3)
    assert np.allclose(v[:, 2], 0) and np.allclose(
        np.linalg.norm(v[:, :2], axis=1), 0.5 * np.sqrt(2)
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_virtual_scan_of_a_plane_matches_the_analytic_ranges(backend):
    sensor = sensor_from_table(
        "s",
        {
            "beams": 8,
            "fov_up_deg": -5,
            "fov_down_deg": -25,
            "width": 64,
            "max_range_m": 100,
            "min_range_m": 0.5,
        },
    )
    cfg = RaycastConfig(backend=backend)
    scene = StaticScene.from_tiles([plane_tile()], cfg, 0.1)
    vs = raycast_scan(scene, DynamicMeshes.empty(), sensor, np.eye(4), np.eye(4), backend)
    el = np.radians(np.asarray(sensor.elevations_deg))
    expected = 1.7 / np.sin(-el)
    assert vs.mask.all()
    assert np.allclose(vs.range_m, expected[:, None], rtol=1e-4)
    assert np.all(vs.semantic == 11) and np.allclose(vs.surface_intensity, 0.3)
    assert np.all(vs.hit_kind == 1)


def test_nearest_hit_wins_and_carries_labels():
    sensor = sensor_from_table(
        "s",
        {
            "beams": 3,
            "fov_up_deg": 1,
            "fov_down_deg": -1,
            "width": 360,
            "max_range_m": 100,
            "min_range_m": 0.5,
        },
    )
    # A wall (manmade) 20 m ahead; a moving car face 10 m ahead in front of part of it.
    wall = plane_tile(z=0.0, extent=10.0, label=15)
    wall.points[:] = wall.points[:, [2, 0, 1]] + [20.0, 0.0, 0.0]
    wall.normal[:] = [1, 0, 0]
    scene = StaticScene.from_tiles([wall], RaycastConfig(), 0.1)
    v = np.array([[10, -1, -1], [10, 1, -1], [10, 1, 1], [10, -1, 1]], np.float32)
    car = DynamicMeshes(
        v,
        np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        np.array([4, 4], np.uint8),
        np.array([9, 9], np.uint32),
        np.array([0.0, 1.0, 1.0, 0.0], np.float32),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.float32),
    )
    vs = raycast_scan(scene, car, sensor, np.eye(4), np.eye(4))
    ahead = sensor.width // 2  # column looking along +x (centred half a column off)
    az = sensor.column_azimuths_rad()
    assert vs.range_m[1, ahead] == pytest.approx(10.0 / np.cos(az[ahead]), abs=1e-4)
    assert vs.semantic[1, ahead] == 4 and vs.instance[1, ahead] == 9 and vs.hit_kind[1, ahead] == 2
    side = ahead + 20  # 20 degrees right: past the car, onto the wall
    assert vs.semantic[1, side] == 15 and vs.hit_kind[1, side] == 1
    assert vs.range_m[1, side] == pytest.approx(20.0 / np.cos(az[side]), rel=1e-4)
    behind = 0
    assert not vs.mask[1, behind] and vs.range_m[1, behind] == 0 and vs.semantic[1, behind] == 0


def test_range_limits_and_virtual_pose():
    sensor = preset("hdl32")
    scene = StaticScene.from_tiles([plane_tile(z=0.0)], RaycastConfig(), 0.1)
    T = np.eye(4)
    T[2, 3] = 1.84  # sensor 1.84 m above the plane z = 0
    vs = raycast_scan(scene, DynamicMeshes.empty(), sensor, T, T)
    hit_rows = vs.mask.any(axis=1)
    el = np.asarray(sensor.elevations_deg)
    assert not hit_rows[el >= 0].any()  # upward beams see nothing
    r = 1.84 / np.sin(-np.radians(el[el < -4]))
    assert np.allclose(vs.range_m[el < -4].mean(axis=1), r, rtol=1e-3)
    assert vs.range_m[vs.mask].min() >= sensor.min_range_m


@pytest.mark.parametrize("backend", ["open3d", "embreex"])
def test_backends_agree_on_a_random_scene(backend):
    rng = np.random.default_rng(0)
    v = rng.uniform(-10, 10, (600, 3)).astype(np.float32)
    f = rng.integers(0, 600, (200, 3))
    d = rng.normal(size=(2000, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # One origin for every ray, as the stage passes it (a broadcast view, not a copy).
    o = np.broadcast_to(np.array([0.5, -0.25, 0.1], np.float32), d.shape)
    a = build_scene(v, f, "embree").cast(o, d)
    b = build_scene(v, f, backend).cast(o, d)
    assert np.array_equal(a[1], b[1])
    hit = a[1] >= 0
    assert hit.sum() > 100
    assert np.allclose(a[0][hit], b[0][hit], rtol=1e-5)
    assert np.allclose(a[2][hit], b[2][hit], atol=1e-4)  # barycentric u, v of the hit
    assert np.isinf(a[0][~hit]).all() and (a[2][~hit] == 0).all()


def test_embree_scene_keeps_its_buffers_and_refuses_bad_indices():
    from adaptlps.preprocess.embree import EmbreeScene

    v = np.array([[2.0, -1.0, -1.0], [2.0, 1.0, -1.0], [2.0, 0.0, 1.0]])  # float64, copied
    scene = EmbreeScene(v, np.array([[0, 1, 2]]))
    v[:] = 0  # the caller's array may change: Embree reads the scene's own copy
    t, prim, uv = scene.cast(np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0]], np.float32))
    assert t[0] == pytest.approx(2.0, abs=1e-6) and prim[0] == 0
    # (2, 0, 0) = (1 - u - v) v0 + u v1 + v v2
    assert uv[0] == pytest.approx([0.25, 0.5], abs=1e-5)
    with pytest.raises(ValueError, match="past the last vertex"):
        EmbreeScene(v, np.array([[0, 1, 3]]))


def test_embree_scene_uses_padded_float32_buffers_in_place():
    from adaptlps.preprocess.embree import EmbreeScene, vertex_buffer

    tri = np.array([[2.0, -1.0, -1.0], [2.0, 1.0, -1.0], [2.0, 0.0, 1.0]], np.float32)
    padded = vertex_buffer(3)
    padded[...] = tri
    f = np.array([[0, 1, 2]], np.int32)
    scene = EmbreeScene(padded, f)
    assert np.shares_memory(scene._vertices, padded) and np.shares_memory(scene._faces, f)
    # A plain float32 array has no padding after its last vertex: Embree gets a copy.
    assert not np.shares_memory(EmbreeScene(tri, f)._vertices, tri)
    with pytest.raises(ValueError, match="negative"):
        EmbreeScene(tri, np.array([[0, 1, -1]]))
    t, prim, _ = scene.cast(np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0]], np.float32))
    assert t[0] == pytest.approx(2.0, abs=1e-6) and prim[0] == 0


def test_quad_surfels_hit_what_their_two_triangles_hit():
    from adaptlps.preprocess.embree import EmbreeScene

    rng = np.random.default_rng(3)
    # Surfels apart from each other (no occlusion), facing the origin, 5-15 m away.
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    keep = np.ones(len(d), bool)
    for i in range(len(d)):  # drop directions closer than ~6 degrees to a kept one
        keep[i] = keep[i] and not (d[:i][keep[:i]] @ d[i] > 0.995).any()
    d = d[keep]
    pts = (d * rng.uniform(5, 15, (len(d), 1))).astype(np.float32)
    normals = (-d).astype(np.float32)
    half = np.full(len(d), 0.2, np.float32)
    v, tri = surfel_mesh(pts, normals, half, "square")
    vq, quad = surfel_mesh(pts, normals, half, "square", quads=True)
    assert np.array_equal(v, vq) and quad.shape == (len(d), 4) and tri.shape == (2 * len(d), 3)
    # Rays through points inside each surfel (off its edges), and rays past every surfel.
    a, b = rng.uniform(0.05, 0.95, (2, len(d), 1)).astype(np.float32)
    c = vq[quad]  # (M, 4, 3) corners
    target = c[:, 0] + a * (c[:, 1] - c[:, 0]) + b * (c[:, 3] - c[:, 0])
    edge = c[:, 1] - c[:, 0]  # along the surfel: 0.3 m from the centre is past its edge
    past = pts + 0.3 * edge / np.linalg.norm(edge, axis=1, keepdims=True)
    rays = np.concatenate([target, past]).astype(np.float32)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o = np.zeros_like(rays)
    t2, p2, _ = EmbreeScene(v, tri).cast(o, rays)
    t4, p4, _ = EmbreeScene(vq, quad).cast(o, rays)
    m = len(d)
    assert np.array_equal(p4[:m], np.arange(m)) and np.array_equal(p2[:m] // 2, np.arange(m))
    assert np.allclose(t4[:m], t2[:m], rtol=1e-5)
    assert (p4[m:] == p2[m:] // 2).all() and (p4[m:] == -1).mean() > 0.9
    with pytest.raises(ValueError, match="quads"):
        EmbreeScene(vq, quad[:, :2])


def test_a_fast_built_scene_hits_what_the_medium_one_hits():
    # The scan's dynamic meshes are built at Embree's low quality: the BVH differs, the nearest
    # hits must not. A cloud of small overlapping triangles (occlusion everywhere) and rays
    # from the origin in every direction.
    from adaptlps.preprocess.embree import EmbreeScene

    rng = np.random.default_rng(8)
    centres = rng.normal(size=(4000, 3)) * [6.0, 6.0, 1.5] + [10.0, 0.0, 0.0]
    v = (centres[:, None, :] + rng.normal(scale=0.3, size=(4000, 3, 3))).reshape(-1, 3)
    v = v.astype(np.float32)
    tri = np.arange(len(v), dtype=np.int32).reshape(-1, 3)
    rays = rng.normal(size=(50_000, 3)).astype(np.float32)
    rays[: len(rays) // 2, 0] = np.abs(rays[: len(rays) // 2, 0]) + 1.0  # half towards the cloud
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o = np.zeros_like(rays)
    t1, p1, uv1 = EmbreeScene(v, tri).cast(o, rays)
    t0, p0, uv0 = EmbreeScene(v, tri, fast_build=True).cast(o, rays)
    assert (p1 >= 0).mean() > 0.3
    np.testing.assert_array_equal(p0, p1)
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_array_equal(uv0, uv1)


def test_embree_scenes_of_quad_surfels_label_as_open3d_triangles():
    # The stage casts quads with the direct backend and triangles with Open3D: same labels.
    sensor = preset("hdl32")
    tiles = [plane_tile(z=z, extent=10.0, label=lab) for z, lab in ((-1.7, 11), (-2.5, 12))]
    T = np.eye(4)
    scans = {}
    for backend in ("embree", "open3d"):
        scene = StaticScene.from_tiles(tiles, RaycastConfig(backend=backend), 0.1)
        assert scene.faces_per_surfel == (1 if backend == "embree" else 2)
        scans[backend] = raycast_scan(scene, DynamicMeshes.empty(), sensor, T, T)
    a, b = scans["embree"], scans["open3d"]
    assert a.mask.sum() > 1000 and np.array_equal(a.mask, b.mask)
    assert np.array_equal(a.semantic, b.semantic) and np.allclose(a.range_m, b.range_m, atol=1e-4)


def test_block_scenes_instance_tile_scenes_and_reuse_them():
    from adaptlps.preprocess.stages.raycast import TileScenes

    sensor = preset("hdl32")
    tiles = [
        plane_tile(z=z, extent=10.0, label=label)
        for z, label in ((-1.7, 11), (-2.5, 12), (-3.1, 13))
    ]
    cfg = RaycastConfig(backend="embree")
    cache = TileScenes()
    T = np.eye(4)
    plain = raycast_scan(
        StaticScene.from_tiles(tiles[:2], cfg, 0.1), DynamicMeshes.empty(), sensor, T, T
    )
    first = StaticScene.from_tiles(tiles[:2], cfg, 0.1, (0, 1), tile_scenes=cache)
    inst = raycast_scan(first, DynamicMeshes.empty(), sensor, T, T)
    # The same nearest surfels: the upper plane hides the lower one, labels follow the hit.
    assert inst.mask.sum() > 1000
    assert np.array_equal(inst.semantic, plain.semantic) and (inst.semantic[inst.mask] == 11).all()
    assert np.allclose(inst.range_m, plain.range_m)
    assert cache.built == 2
    # The next block reaches tiles 1 and 2: tile 1's scene is reused, tile 0's dropped.
    second = StaticScene.from_tiles(tiles[1:], cfg, 0.1, (1, 2), tile_scenes=cache)
    assert cache.built == 3 and second.scene.parts[0] is first.scene.parts[1]
    below = raycast_scan(second, DynamicMeshes.empty(), sensor, T, T)
    assert (below.semantic[below.mask] == 12).all()
    assert len(cache._scenes) == 2


def test_embree_library_override_must_exist(monkeypatch, tmp_path):
    from adaptlps.preprocess.embree import _library_path

    monkeypatch.setenv("ADAPTLPS_EMBREE", str(tmp_path / "libembree4.so"))
    with pytest.raises(ImportError, match="ADAPTLPS_EMBREE=.*no such file"):
        _library_path()
    monkeypatch.delenv("ADAPTLPS_EMBREE")
    assert "embree4" in _library_path()  # the one embreex ships


def test_scene_cache_evicts_before_it_builds():
    # A block scene takes GBs: the old one must be gone before the new one is built.
    cache = SceneCache(1)
    alive = []

    def build(name):
        def make():
            assert len(cache._scenes) == 0, "the old scene is still cached while building"
            alive.append(name)
            return name

        return make

    assert cache.get("a", build("a")) == "a"
    assert cache.get("a", build("x")) == "a"  # a hit builds nothing
    assert cache.get("b", build("b")) == "b"
    assert alive == ["a", "b"] and list(cache._scenes) == ["b"]


def test_block_scenes_keep_tiles_and_a_whole_map_scene_drops_them(tmp_path):
    import zarr

    from adaptlps.preprocess.config import MapConfig
    from adaptlps.preprocess.stages import raycast
    from adaptlps.preprocess.stages.aggregate import StaticMap, StaticPoints, write_static_map

    rng = np.random.default_rng(0)
    xs = np.arange(0.0, 60.0, 5.0)
    positions = np.c_[xs, np.zeros((len(xs), 2))]
    scans = []
    for x in xs:
        p = np.c_[rng.uniform(-20, 20, (3000, 2)), np.full(3000, -1.5)].astype(np.float32)
        T = np.eye(4)
        T[0, 3] = x
        n = len(p)
        scans.append(
            StaticPoints(
                p, np.full(n, 0.3, np.float32), np.full(n, 11, np.uint8), np.zeros(n, np.uint32), T
            )
        )
    group = zarr.open_group(str(tmp_path / "map.zarr"), mode="w")
    cfg_map = MapConfig(tile_m=10.0, max_range_m=15.0)
    write_static_map(group, scans, positions, positions[0], cfg_map, 0.0, tmp_path / "spill")
    static_map = StaticMap(group)
    cfg = RaycastConfig(backend="embree", scene_block_m=20.0)
    raycast.clear_scenes()
    block = raycast.block_scene(static_map, (1, 0), cfg, 10.0, "challenge16", "m")
    kept = len(raycast._TILE_SCENES._scenes)
    assert kept == len(block.tiles) > 1 and block.faces_per_surfel == 1
    whole = raycast.block_scene(static_map, raycast.WHOLE_MAP, cfg, 10.0, "challenge16", "m")
    assert len(whole.tiles) == len(static_map.tile_ij) and not raycast._TILE_SCENES._scenes
    raycast.clear_scenes()
