"""Planning cost of a nuScenes-like root: the fingerprint of each scene, old walk against new.

Builds a root in a temporary folder with ``--scenes`` scenes of ``--keyframes`` LIDAR_TOP
keyframes (empty .pcd.bin and lidarseg files, real table layout) plus ``--others`` unrelated
files (camera images), then times per scene:

- walk: the former ``fingerprint_files(root, scene)``, which stats every file under the root;
- exact: opening the scene's reader (index parsed once per process) and hashing
  ``reader.input_files()`` only.

    python benchmarks/bench_fingerprint.py [--scenes 40] [--keyframes 40] [--others 100000]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

from adaptlps.preprocess.datasets import open_reader
from adaptlps.preprocess.stages import scans


def _token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def build(root: Path, n_scenes: int, n_key: int, n_others: int) -> None:
    version = root / "v1.0-trainval"
    for d in (version, root / "samples/LIDAR_TOP", root / "lidarseg/v1.0-trainval"):
        d.mkdir(parents=True, exist_ok=True)
    lidar = {"token": _token("lidar"), "channel": "LIDAR_TOP", "modality": "lidar"}
    cs = {"token": _token("cs"), "sensor_token": lidar["token"], "translation": [0, 0, 1.84],
          "rotation": [1, 0, 0, 0], "camera_intrinsic": []}  # fmt: skip
    scene, sample, sd, ego, seg = [], [], [], [], []
    for s in range(n_scenes):
        name = f"scene-{s:04d}"
        scene.append({"token": _token(name), "name": name})
        for k in range(n_key):
            t, stamp = _token(name, k), 1_500_000_000_000_000 + s * 10**9 + k * 500_000
            sample.append({"token": t, "scene_token": _token(name), "timestamp": stamp})
            fname = f"samples/LIDAR_TOP/n000__LIDAR_TOP__{stamp}.pcd.bin"
            (root / fname).touch()
            seg_name = f"lidarseg/v1.0-trainval/{t}_lidarseg.bin"
            (root / seg_name).touch()
            sd.append({"token": t, "sample_token": t, "ego_pose_token": t,
                       "calibrated_sensor_token": cs["token"], "timestamp": stamp,
                       "is_key_frame": True, "filename": fname})  # fmt: skip
            ego.append({"token": t, "timestamp": stamp, "rotation": [1, 0, 0, 0],
                        "translation": [k, 0, 0]})  # fmt: skip
            seg.append({"token": t, "sample_data_token": t, "filename": seg_name})
    tables = {"scene": scene, "sample": sample, "sample_data": sd, "ego_pose": ego,
              "calibrated_sensor": [cs], "sensor": [lidar], "lidarseg": seg}  # fmt: skip
    for name, rows in tables.items():
        (version / f"{name}.json").write_text(json.dumps(rows))
    cams = root / "samples" / "CAM_FRONT"
    cams.mkdir(parents=True)
    for i in range(n_others):
        (cams / f"n000__CAM_FRONT__{i:09d}.jpg").touch()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--keyframes", type=int, default=40)
    ap.add_argument("--others", type=int, default=100_000)
    ap.add_argument("--walk-scenes", type=int, default=3, help="scenes timed with the walk")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "nuscenes"
        t0 = time.perf_counter()
        build(root, args.scenes, args.keyframes, args.others)
        n_files = sum(len(f) for _, _, f in os.walk(root))
        print(f"root: {n_files} files ({args.scenes} scenes x {args.keyframes} keyframes, "
              f"{args.others} others), built in {time.perf_counter() - t0:.1f} s")  # fmt: skip
        names = [f"scene-{s:04d}" for s in range(args.scenes)]

        t0 = time.perf_counter()
        for s in names[: args.walk_scenes]:
            scans._walk_files.cache_clear()  # each scene walked, as the runner did
            scans.fingerprint_files(str(root), s)
        walk = (time.perf_counter() - t0) / args.walk_scenes
        print(f"walk (former): {walk * 1e3:8.1f} ms per scene "
              f"({walk / n_files * 1e6:.2f} us per file under the root)")  # fmt: skip

        t0 = time.perf_counter()
        reader = open_reader("nuscenes", root, names[0], labels=False)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_listed = 0
        for s in names:
            reader = open_reader("nuscenes", root, s, labels=False)
            files = reader.input_files()
            n_listed += len(files)
            scans.fingerprint_files(str(root), s, files)
        exact = (time.perf_counter() - t0) / len(names)
        per = n_listed / len(names)
        print(f"exact (new):   {exact * 1e3:8.1f} ms per scene ({per:.0f} files each; reader "
              f"open + list + stat), index parse once: {first * 1e3:.0f} ms")  # fmt: skip
        print(f"850 scenes: walk {walk * 850 / 60:.1f} min, exact {exact * 850:.1f} s")


if __name__ == "__main__":
    main()
