"""The trainer's device check: GPU preset, AMP, evaluation, and 2-process DDP on 2 GPUs.

    python scripts/gpu_check.py OUT [--steps 200] [--device cuda|cpu] [--method adaptlps]

Writes toy shard stores (adaptlps.train.toy: 32 x 1024 scans, no dataset needed), trains the
``gpu`` model preset with bf16 autocast for ``--steps`` steps (AdamW, cosine schedule), evaluates
source and target validation, and when two or more GPUs are present runs the same job as two
processes under torchrun (SyncBatchNorm, one all-reduce per step). Prints one JSON summary and
writes it to OUT/gpu-check.json: seconds per step, peak GPU memory, PQ, the learned-ness report,
and the DDP run's outcome. ``--device cpu --steps 3`` runs the same path on a CPU, for the test
suite. Used by scripts/gpu-check.sh.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from adaptlps.train.config import MODEL_PRESETS, TrainConfig
from adaptlps.train.loop import train
from adaptlps.train.toy import write_store


def toy_shards(root: Path, n_train: int, n_val: int, width: int) -> Path:
    """Virtual and target stores of 32 x ``width`` toy scans (skipped when already there)."""
    if (root / ".complete").exists():
        return root
    root.mkdir(parents=True, exist_ok=True)
    stores = (
        ("virtual", "train", n_train),
        ("virtual", "val", n_val),
        ("target", "train", n_train),
        ("target", "val", n_val),
    )
    for k, (role, split, n) in enumerate(stores):
        write_store(root / f"{role}_{split}.zarr", role, split, n, seed=k + 1, W=width)
    (root / ".complete").touch()
    return root


def config(out_dir: Path, method: str, steps: int, device: str, model: str) -> TrainConfig:
    """The check's run: AdamW with a cosine schedule, bf16 autocast on CUDA."""
    return TrainConfig(
        method=method,
        model=MODEL_PRESETS[model],
        device=device,
        amp=True,
        optimizer="adamw",
        lr_schedule="cosine",
        warmup_steps=min(20, steps // 4),
        steps=steps,
        steps_per_epoch=max(steps // 2, 1),
        batch_size=4,
        crop_width=768 if model == "gpu" else 256,
        workers=2 if device == "cuda" else 0,
        progress=False,
        patience=0,
        out_dir=str(out_dir),
    )


def ddp(shards: Path, out_dir: Path, method: str, steps: int) -> dict:
    """The same job as two processes under torchrun; its exit status and last lines."""
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "adaptlps.train.cli", str(shards), "--method", method,
        "--set", f"steps={steps}", "--set", f"steps_per_epoch={max(steps // 2, 1)}",
        "--set", "model=gpu", "--set", "optimizer=adamw", "--set", "lr_schedule=cosine",
        "--set", "progress=false", "--set", "patience=0", "--set", "batch_size=2",
        "--set", f"out_dir={out_dir}",
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    return {
        "returncode": done.returncode,
        "seconds": round(time.perf_counter() - t0, 1),
        "tail": (done.stdout + done.stderr).strip().splitlines()[-12:],
    }


def main() -> None:
    """Train, evaluate, run DDP where there are two GPUs; print and write the summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--method", default="adaptlps")
    parser.add_argument("--model", default=None, help="preset (default: gpu on cuda, else cpu)")
    args = parser.parse_args()
    model = args.model or ("gpu" if args.device == "cuda" else "cpu")
    width = 1024 if args.device == "cuda" else 256
    shards = toy_shards(args.out / "shards", 32 if args.device == "cuda" else 6, 8, width)
    summary: dict = {
        "device": torch.cuda.get_device_name(0) if args.device == "cuda" else "cpu",
        "gpus": torch.cuda.device_count(),
        "torch": torch.__version__,
        "model": model,
        "method": args.method,
        "steps": args.steps,
    }
    run_dir = args.out / "single"
    if (run_dir / "last.pt").exists():
        for f in run_dir.iterdir():
            f.unlink()
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    result = train(config(run_dir, args.method, args.steps, args.device, model), shards)
    wall = time.perf_counter() - t0
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = records[-1]
    peak = torch.cuda.max_memory_allocated() / 2**20 if args.device == "cuda" else None
    summary.update(
        wall_s=round(wall, 1),
        s_per_step=round(sum(r["train_s"] for r in records) / args.steps, 4),
        peak_gpu_mib=None if peak is None else round(peak),
        source_val={k: last["source_val"][k] for k in ("PQ", "PQ_th", "mIoU")},
        target_val={k: last["target_val"][k] for k in ("PQ", "PQ_th", "mIoU")},
        learning=result.learning,
    )
    if args.device == "cuda" and torch.cuda.device_count() >= 2:
        summary["ddp"] = ddp(shards, args.out / "ddp", args.method, max(args.steps // 4, 10))
    else:
        summary["ddp"] = "skipped: fewer than 2 GPUs"
    text = json.dumps(summary, indent=2, default=str)
    (args.out / "gpu-check.json").write_text(text)
    print(text)
    if isinstance(summary["ddp"], dict) and summary["ddp"]["returncode"] != 0:
        sys.exit(1)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
