"""Shard-store write and read cost per scan: zarr codecs, and scan-by-scan against block writes.

    python benchmarks/bench_store.py [--shard PATH] [--scans 32]

Reads ``--scans`` scans of a shard store (default: the first ``shards/*/virtual-train.zarr``;
run ``make virtual-scans`` first) and writes them into fresh stores of one scan per chunk, as
``ShardWriter`` does: each codec once scan by scan (four zarr calls per scan) and once in blocks
(one call per array for all the scans). CPU milliseconds per scan (all threads: zarr compresses
in a thread pool), the size on disk, and the read time of every scan one by one.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from adaptlps.shared.store import compressors_for

REPO = Path(__file__).resolve().parents[1]
ARRAYS = ("range_image", "mask", "semantic", "instance")

# A list of codecs for every array, or a function of the array's dtype.
CODECS = {
    "zstd level 3 (zarr's default)": "auto",
    "zstd level 1": [ZstdCodec(level=1)],
    "blosc lz4 bitshuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")],
    "blosc lz4 shuffle": [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")],
    "by dtype (adaptlps)": compressors_for,
    "none": None,
}


def load(path: Path, n: int) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(path), mode="r")
    n = min(n, g["range_image"].shape[0])
    return {k: g[k][:n] for k in ARRAYS}


def one(data: dict[str, np.ndarray], compressors, block: bool) -> dict:
    n = len(data["mask"])
    tmp = Path(tempfile.mkdtemp(prefix="adaptlps-store-"))
    try:
        g = zarr.open_group(str(tmp), mode="w")
        arrays = {
            k: g.create_array(
                k,
                shape=a.shape,
                chunks=(1, *a.shape[1:]),
                dtype=a.dtype,
                compressors=compressors(a.dtype) if callable(compressors) else compressors,
            )
            for k, a in data.items()
        }
        c = time.process_time()
        if block:
            for k, a in data.items():
                arrays[k][:] = a
        else:
            for i in range(n):
                for k, a in data.items():
                    arrays[k][i] = a[i]
        write_ms = (time.process_time() - c) * 1e3 / n
        c = time.process_time()
        for i in range(n):
            for k in arrays:
                arrays[k][i]
        read_ms = (time.process_time() - c) * 1e3 / n
        size = sum(f.stat().st_size for f in tmp.rglob("*") if f.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"write_cpu_ms": write_ms, "read_cpu_ms": read_ms, "kb_per_scan": size / n / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--shard", type=Path, default=None)
    ap.add_argument("--scans", type=int, default=32)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    shard = args.shard or next(iter(sorted(REPO.glob("shards/*/virtual-train.zarr"))), None)
    if shard is None:
        raise SystemExit("no shard store found: pass --shard or run `make virtual-scans` first")
    data = load(shard, args.scans)
    shape = "x".join(map(str, data["mask"].shape[1:]))
    print(f"{shard}: {len(data['mask'])} scans of {shape}")
    result = {"shard": str(shard), "scans": len(data["mask"]), "runs": {}}
    for name, codec in CODECS.items():
        for block in (False, True):
            r = one(data, codec, block)
            label = f"{name}, {'blocks' if block else 'scan by scan'}"
            result["runs"][label] = r
            print(
                f"  {label:45s} write {r['write_cpu_ms']:6.2f} ms/scan  "
                f"read {r['read_cpu_ms']:5.2f} ms/scan  {r['kb_per_scan']:6.1f} KB/scan"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
