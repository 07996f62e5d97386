"""Shard-store write and read cost per scan: zarr codecs, and scan-by-scan against block writes.

    python benchmarks/bench_store.py [--shard PATH] [--scans 32]

Reads ``--scans`` scans of a shard store (default: the first ``shards/*/virtual-train.zarr``;
run ``make virtual-scans`` first) and writes them into fresh stores of one scan per chunk, as
``ShardWriter`` does: each codec once scan by scan (four zarr calls per scan) and once in blocks
(one call per array for all the scans). CPU milliseconds per scan (all threads: zarr compresses
in a thread pool), the size on disk, and the read time of every scan one by one; then the range
images encoded and decoded by the codec alone (no zarr).

Measured (2 cores, the demo world's stores, 64 scans, 2026-12-24): zstd level 1 against the
per-dtype choice (shuffled lz4 for floats): a 32x1024 virtual store written in blocks 9.01 against
5.94 ms/scan, read 5.16 against 3.37, 393 against 366 KB; a 64x1024 source store 10.31 against
9.45, read 5.30 against 5.24, 934 against 929 KB. The range image alone: encode 1.57 against
0.77 ms and decode 0.55 against 0.19 (virtual), 3.94 against 1.69 and 1.40 against 0.35 (source).
Runs vary by 1-2 ms/scan between repeats: zarr's own cost (about 5 ms a scan written with no
codec) hides most of the codec's difference.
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


def codec_alone(data: dict[str, np.ndarray]) -> dict:
    """Encode and decode of each scan's range image by the codec alone (numcodecs, one thread):
    what zarr's per-chunk cost hides in the store runs above."""
    import numcodecs

    numcodecs.blosc.set_nthreads(1)
    codecs = {
        "zstd level 1": numcodecs.Zstd(1),
        "blosc lz4 shuffle": numcodecs.Blosc("lz4", 5, numcodecs.Blosc.SHUFFLE),
    }
    images = [np.ascontiguousarray(x) for x in data["range_image"]]
    out = {}
    for name, codec in codecs.items():
        c = time.process_time()
        encoded = [codec.encode(x) for x in images]
        enc = time.process_time() - c
        c = time.process_time()
        for e in encoded:
            codec.decode(e)
        dec = time.process_time() - c
        raw = sum(x.nbytes for x in images)
        out[name] = {
            "encode_cpu_ms": enc * 1e3 / len(images),
            "decode_cpu_ms": dec * 1e3 / len(images),
            "ratio": raw / sum(len(e) for e in encoded),
        }
    return out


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
    result["range_image_codec_alone"] = codec_alone(data)
    for name, r in result["range_image_codec_alone"].items():
        print(
            f"  {'range_image, ' + name + ' alone':45s} encode {r['encode_cpu_ms']:5.2f} ms/scan  "
            f"decode {r['decode_cpu_ms']:5.2f} ms/scan  ratio {r['ratio']:.2f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
