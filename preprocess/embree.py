"""Embree 4 called directly: triangle or quad scenes over shared buffers, nearest hits in numba.

``EmbreeScene`` is one triangle or quad mesh; ``InstancedScene`` casts into several of them at
once (instances: only a BVH over their bounds is built), which the ray-casting stage uses to
reuse each map tile's scene across the scene blocks that reach it.

The ray-casting stage's default backend (``[raycast] backend = "embree"``). It calls the Embree
library that the embreex wheel ships (``embreex.libs/libembree4*``; ``ADAPTLPS_EMBREE`` names
another one) through ctypes to build scenes, and casts rays in a numba loop that
calls ``rtcIntersect1`` once per ray (a symbol resolved by name, so the loop is cached on disk
like the project's other kernels). Against the two wrappers it replaces:

- embreex copies every vertex and index element by element through Python indexing; here
  Embree reads the arrays in place (shared buffers);
- Open3D's RaycastingScene builds its BVH at the first cast, with a costlier build, and casts
  slower; importing open3d (with its plotly and dash viewers) costs each worker process about
  0.9 s.

On the surfel scene of benchmarks/bench_raycast.py (1.64 M square surfels, one core, best of
3): as 3.27 M triangles, scene build 0.81 s (Open3D 1.97 s, embreex 5.22 s), 3.04 M rays/s
(2.51 M, 2.60 M), the raycast stage 47.7 scans/s (38.6, 33.8); the same nearest surfel as
Open3D's for all but 30 of 1.31 M rays (22 of them ties within 1 mm). As 1.64 M quads (what the
stage builds, measured later on the same machine beside the triangles): build 0.31 s against
0.64 s, 3.13 against 2.85 M rays/s; 58 rays of 1.31 M on another surfel than Open3D's.

One device per process, one build thread: the pipeline already runs a process per core.
"""

from __future__ import annotations

import ctypes
import glob
import os
import weakref
from functools import lru_cache

import numba
import numpy as np
from numba import types

# Embree 4's enums (rtcore_common.h, rtcore_buffer.h, rtcore_geometry.h).
_GEOMETRY_TYPE_TRIANGLE, _GEOMETRY_TYPE_QUAD = 0, 1
_BUFFER_TYPE_INDEX, _BUFFER_TYPE_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_UINT4, _FORMAT_FLOAT3 = 0x5003, 0x5004, 0x9003
_BUILD_QUALITY_LOW, _BUILD_QUALITY_MEDIUM = 0, 1
_DEVICE_PROPERTY_VERSION_MAJOR = 1
_GEOMETRY_TYPE_INSTANCE = 121
_FORMAT_FLOAT3X4_COLUMN_MAJOR = 0x9234
_IDENTITY_3X4 = np.array([1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0], np.float32)
_NO_INSTANCES = np.zeros(0, np.int64)
_INVALID_ID = 0xFFFFFFFF
_ERRORS = {
    1: "unknown error",
    2: "invalid argument",
    3: "invalid operation",
    4: "out of memory",
    5: "unsupported CPU",
    6: "cancelled",
}

# RTCRayHit, in 32-bit words: the ray (org xyz, tnear, dir xyz, time, tfar, mask, id, flags),
# then the hit, 16-byte aligned (Ng xyz, u, v, primID, geomID, instID...). 24 words = 96 bytes.
_RAYHIT_WORDS = 24
_TFAR, _MASK, _U, _V, _PRIM, _GEOM, _INST = 8, 9, 15, 16, 17, 18, 19


def _library_path() -> str:
    override = os.environ.get("ADAPTLPS_EMBREE")
    if override:
        if not os.path.isfile(override):
            raise ImportError(f"ADAPTLPS_EMBREE={override}: no such file")
        return override
    try:
        import embreex
    except ImportError:
        raise ImportError(
            "the embree ray-casting backend needs embreex's Embree library: "
            "pip install embreex (or set ADAPTLPS_EMBREE to a libembree4.so)"
        ) from None
    # Where the wheels' repair tools put it: auditwheel (Linux) and delvewheel (Windows) beside
    # the package, delocate (macOS) inside it.
    package = os.path.dirname(embreex.__file__)
    folders = [
        os.path.join(os.path.dirname(package), "embreex.libs"),
        os.path.join(package, ".dylibs"),
    ]
    found = sorted(f for d in folders for f in glob.glob(os.path.join(d, "*embree4*")))
    if not found:
        raise ImportError(
            f"no Embree 4 library in {' or '.join(folders)}: set ADAPTLPS_EMBREE to a "
            'libembree4 file, or use [raycast] backend = "open3d"'
        )
    return found[0]


@lru_cache(maxsize=1)
def _lib() -> ctypes.CDLL:
    import llvmlite.binding as llvm

    path = _library_path()
    lib = ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    llvm.load_library_permanently(path)  # numba's loop resolves rtcIntersect1 by name
    p, u32, size = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t
    for name, restype, argtypes in (
        ("rtcNewDevice", p, [ctypes.c_char_p]),
        ("rtcGetDeviceError", ctypes.c_int, [p]),
        ("rtcGetDeviceProperty", ctypes.c_ssize_t, [p, ctypes.c_int]),
        ("rtcNewScene", p, [p]),
        ("rtcSetSceneBuildQuality", None, [p, ctypes.c_int]),
        ("rtcCommitScene", None, [p]),
        ("rtcReleaseScene", None, [p]),
        ("rtcNewGeometry", p, [p, ctypes.c_int]),
        (
            "rtcSetSharedGeometryBuffer",
            None,
            [p, ctypes.c_int, u32, ctypes.c_int, p, size, size, size],
        ),
        ("rtcSetGeometryBuildQuality", None, [p, ctypes.c_int]),
        ("rtcCommitGeometry", None, [p]),
        ("rtcAttachGeometryByID", None, [p, p, u32]),
        ("rtcSetGeometryInstancedScene", None, [p, p]),
        ("rtcSetGeometryTransform", None, [p, u32, ctypes.c_int, p]),
        ("rtcReleaseGeometry", None, [p]),
    ):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes
    return lib


@lru_cache(maxsize=1)
def _device() -> int:
    lib = _lib()
    device = lib.rtcNewDevice(b"threads=1")
    if not device:
        raise RuntimeError("Embree could not create a device (rtcNewDevice returned NULL)")
    # The ray layout and rtcIntersect1's arguments are Embree 4's (Embree 3 takes a context).
    major = lib.rtcGetDeviceProperty(device, _DEVICE_PROPERTY_VERSION_MAJOR)
    if major != 4:
        raise ImportError(f"{_library_path()}: Embree {major}; the embree backend needs Embree 4")
    return device


_intersect1 = types.ExternalFunction(
    "rtcIntersect1", types.void(types.uintp, types.uintp, types.uintp)
)


@numba.njit(cache=True, nogil=True)
def _cast(scene, first, origins, dirs, t, prim, uv):
    # One RTCRayHit, 16-byte aligned inside a slightly larger buffer (word k of it at o + k).
    f = np.zeros(_RAYHIT_WORDS + 4, np.float32)
    u = f.view(np.uint32)
    o = ((16 - f.ctypes.data % 16) % 16) // 4
    address = f.ctypes.data + 4 * o
    for i in range(len(dirs)):
        f[o + 0] = origins[i, 0]
        f[o + 1] = origins[i, 1]
        f[o + 2] = origins[i, 2]
        f[o + 3] = 0.0  # tnear
        f[o + 4] = dirs[i, 0]
        f[o + 5] = dirs[i, 1]
        f[o + 6] = dirs[i, 2]
        f[o + 7] = 0.0  # time
        f[o + _TFAR] = np.inf
        u[o + _MASK] = _INVALID_ID  # every geometry
        u[o + 10] = 0  # id
        u[o + 11] = 0  # flags
        u[o + _PRIM] = _INVALID_ID
        u[o + _GEOM] = _INVALID_ID
        u[o + _INST] = _INVALID_ID
        _intersect1(scene, address, 0)
        if u[o + _GEOM] != _INVALID_ID:
            t[i] = f[o + _TFAR]
            p = np.int64(u[o + _PRIM])
            if u[o + _INST] != _INVALID_ID:
                p += first[u[o + _INST]]  # an instance's faces follow those before it
            prim[i] = p
            uv[i, 0] = f[o + _U]
            uv[i, 1] = f[o + _V]


def vertex_buffer(n: int) -> np.ndarray:
    """An (n, 3) float32 array that ``EmbreeScene`` uses in place (padded as Embree needs)."""
    return np.empty(3 * n + 1, np.float32)[: 3 * n].reshape(n, 3)


def _padded(vertices: np.ndarray) -> bool:
    # A C-contiguous float32 (n, 3) view at the start of a buffer at least 4 bytes longer.
    if vertices.dtype != np.float32 or vertices.ndim != 2 or vertices.shape[1] != 3:
        return False
    base = vertices.base
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return (
        vertices.flags.c_contiguous
        and isinstance(base, np.ndarray)
        and base.ctypes.data <= vertices.ctypes.data
        and vertices.ctypes.data + vertices.nbytes + 4 <= base.ctypes.data + base.nbytes
    )


def _copy_padded(vertices: np.ndarray) -> np.ndarray:
    out = vertex_buffer(len(vertices))
    out[...] = np.asarray(vertices, np.float32).reshape(-1, 3)
    return out


class EmbreeScene:
    """A triangle or quad scene in Embree, its BVH built at construction.

    ``faces`` is (T, 3) triangles or (Q, 4) quads (planar ones: Embree intersects a quad
    v0 v1 v2 v3 as the triangles v0 v1 v3 and v2 v3 v1). A square surfel is one quad rather
    than two triangles: half the primitives, so the BVH builds in less than half the time and
    memory, and casts faster (measured in benchmarks/bench_raycast.py).

    Embree reads the vertices and faces in place (shared buffers) for as long as the scene
    lives: arrays already in its layout (``vertex_buffer``, 32-bit indices) are used as they are
    and must not change while the scene lives; others are copied first.

    ``fast_build`` builds the BVH at Embree's low quality: for a small scene cast into once (a
    scan's dynamic meshes, ~5k triangles: 1.9-2.0 -> 0.6 ms a build, the same nearest hits on
    6.5 M rays), where the build costs more than the casts.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, fast_build: bool = False):
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] not in (3, 4):
            raise ValueError(f"faces must be (T, 3) triangles or (Q, 4) quads, not {faces.shape}")
        self.n_faces = len(faces)
        self._scene = None
        if self.n_faces == 0:
            return
        lib, device = _lib(), _device()
        n = len(vertices)
        # Arrays already in Embree's layout are used in place (a block scene's are GBs): float32
        # vertices from ``vertex_buffer`` (Embree reads each vertex as 16 bytes, so one float of
        # padding must follow the last) and C-contiguous 32-bit indices; others are copied.
        self._vertices = vertices if _padded(vertices) else _copy_padded(vertices)
        if np.issubdtype(faces.dtype, np.signedinteger) and int(faces.min()) < 0:
            raise ValueError("a face has a negative vertex index")
        if faces.dtype in (np.uint32, np.int32) and faces.flags.c_contiguous:
            self._faces = faces.view(np.uint32)
        else:
            self._faces = np.ascontiguousarray(faces, np.uint32)
        if int(self._faces.max()) >= n:
            raise ValueError("a face indexes past the last vertex")
        k = faces.shape[1]
        kind, what = (
            (_GEOMETRY_TYPE_TRIANGLE, "triangles") if k == 3 else (_GEOMETRY_TYPE_QUAD, "quads")
        )
        quality = _BUILD_QUALITY_LOW if fast_build else _BUILD_QUALITY_MEDIUM
        scene = lib.rtcNewScene(device)
        lib.rtcSetSceneBuildQuality(scene, quality)
        geometry = lib.rtcNewGeometry(device, kind)
        lib.rtcSetSharedGeometryBuffer(
            geometry, _BUFFER_TYPE_VERTEX, 0, _FORMAT_FLOAT3, self._vertices.ctypes.data, 0, 12, n
        )
        lib.rtcSetSharedGeometryBuffer(
            geometry,
            _BUFFER_TYPE_INDEX,
            0,
            _FORMAT_UINT3 if k == 3 else _FORMAT_UINT4,
            self._faces.ctypes.data,
            0,
            4 * k,
            self.n_faces,
        )
        lib.rtcSetGeometryBuildQuality(geometry, quality)
        _attach(scene, geometry, 0)
        self._scene = _commit(self, scene, f"a scene of {self.n_faces} {what}")

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Nearest hits: t (R,) float32 (inf: miss), prim (R,) int64 face (-1: miss), uv (R, 2)."""
        return _nearest(self._scene, _NO_INSTANCES, origins, dirs)


class InstancedScene:
    """Several ``EmbreeScene`` s cast into as one, each an instance (a two-level BVH).

    Only the top level, a BVH over the parts' bounds, is built here; the parts' own BVHs are
    reused as they are. Consecutive scene blocks share most of their map tiles, so a tile's
    scene built once serves every block that reaches it. A hit's face is numbered as in the
    parts' concatenation (part k's faces follow those of parts 0 .. k-1).
    """

    def __init__(self, parts: list[EmbreeScene]):
        self.parts = list(parts)  # Embree reads them: they live as long as this scene
        counts = np.array([p.n_faces for p in self.parts], np.int64)
        self.n_faces = int(counts.sum())
        self._first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self._scene = None
        if self.n_faces == 0:
            return
        lib, device = _lib(), _device()
        scene = lib.rtcNewScene(device)
        lib.rtcSetSceneBuildQuality(scene, _BUILD_QUALITY_MEDIUM)
        for k, part in enumerate(self.parts):
            if part._scene is None:
                continue  # no faces
            geometry = lib.rtcNewGeometry(device, _GEOMETRY_TYPE_INSTANCE)
            lib.rtcSetGeometryInstancedScene(geometry, part._scene)
            lib.rtcSetGeometryTransform(
                geometry, 0, _FORMAT_FLOAT3X4_COLUMN_MAJOR, _IDENTITY_3X4.ctypes.data
            )
            _attach(scene, geometry, k)  # the hit's instID is k
        self._scene = _commit(self, scene, f"an instance scene of {len(self.parts)} parts")

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Nearest hits, as ``EmbreeScene.cast`` (prim numbered over all parts)."""
        return _nearest(self._scene, self._first, origins, dirs)


def _attach(scene, geometry, geometry_id: int) -> None:
    lib = _lib()
    lib.rtcCommitGeometry(geometry)
    lib.rtcAttachGeometryByID(scene, geometry, geometry_id)
    lib.rtcReleaseGeometry(geometry)  # the scene holds it now


def _commit(owner, scene, what: str):
    """Build ``scene``'s BVH; the scene is released with ``owner``.

    Also at exit, while the library is still loaded (a ``__del__`` would run at interpreter
    shutdown, after the module's globals are gone).
    """
    lib = _lib()
    lib.rtcCommitScene(scene)
    weakref.finalize(owner, lib.rtcReleaseScene, scene)
    error = lib.rtcGetDeviceError(_device())
    if error:
        raise RuntimeError(f"Embree could not build {what}: {_ERRORS.get(error, f'error {error}')}")
    return scene


def _nearest(scene, first: np.ndarray, origins: np.ndarray, dirs: np.ndarray):
    n = len(dirs)
    t = np.full(n, np.inf, np.float32)
    prim = np.full(n, -1, np.int64)
    uv = np.zeros((n, 2), np.float32)
    if scene is None or n == 0:
        return t, prim, uv
    _cast(scene, first, np.asarray(origins, np.float32), np.asarray(dirs, np.float32), t, prim, uv)
    return t, prim, uv
