"""Trainer speed and memory: training iterations/s, evaluation scans/s, peak memory.

    python benchmarks/bench_train.py                      # CPU model, 32x1024, batch 4
    python benchmarks/bench_train.py --model gpu          # on CUDA when present (bf16 autocast)
    python benchmarks/bench_train.py --shards shards/     # also the loader's scans/s
    python benchmarks/bench_train.py --loss-parts --shards shards/ --widths 512
        A CPU step taken apart (forward, loss, backward, optimizer) on a batch of the stores,
        and the Lovasz term alone. Measured on the demo's stores (4 x 32 x 512, 11 classes
        present; 2 cores, two runs each, the machine's speed drifting 30% between runs): the
        Lovasz term's forward and backward 80-89 ms with every class sorted down the columns,
        42-46 ms with the present classes' rows (losses.lovasz_softmax now), the same gradient
        bit for bit; the loss phase of the step 97-106 -> 44-61 ms.

A training iteration is the full step of the loop: forward, task loss, backward, gradient
clipping, SGD step. Evaluation is forward, post-processing and the panoptic evaluator on the
valid pixels. Inputs are synthetic range images with a ground plane, a wall and box instances.
Peak memory: the process's maximum resident set size on CPU (torch tensors are not seen by
tracemalloc), ``torch.cuda.max_memory_allocated`` on GPU.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
import torch

from adaptlps.shared.labels import CHALLENGE16 as SPACE
from adaptlps.train.config import MODEL_PRESETS, TrainConfig
from adaptlps.train.data import instance_targets
from adaptlps.train.losses import panoptic_loss
from adaptlps.train.metrics import PanopticEvaluator
from adaptlps.train.model import PanopticNet, count_parameters
from adaptlps.train.postprocess import panoptic_from_outputs


def synthetic_batch(B: int, H: int, W: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    things = SPACE.thing_mask()
    items = []
    for _ in range(B):
        rows = np.arange(H)[:, None].repeat(W, 1)
        sem = np.where(rows > H // 2, SPACE.index("driveable_surface"), SPACE.index("manmade"))
        inst = np.zeros((H, W), np.int64)
        for k in range(1, 13):
            r0, c0 = rng.integers(H // 3, H // 2), rng.integers(0, W - 40)
            box = (slice(r0, r0 + H // 5), slice(c0, c0 + int(rng.integers(8, 40))))
            sem[box], inst[box] = SPACE.index("car"), k
        mask = rng.random((H, W)) > 0.1
        sem, inst = np.where(mask, sem, 0), np.where(mask, inst, 0)
        image = np.where(mask, rng.standard_normal((5, H, W)), 0).astype(np.float32)
        xyz = image[1:4] * 10
        center, offset = instance_targets(sem, inst, mask, things, 2.0, xyz)
        items.append(
            dict(
                image=image,
                xyz=xyz,
                mask=mask,
                semantic=sem,
                instance=inst,
                center=center,
                offset=offset,
            )
        )
    return {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench(
    model_name: str,
    device: torch.device,
    B: int,
    H: int,
    W: int,
    steps: int,
    amp: bool,
    channels_last: bool = False,
    cpu_bf16: bool = False,
    compile: bool = False,
) -> dict:
    torch.manual_seed(0)
    cfg = TrainConfig(model=MODEL_PRESETS[model_name])
    model = PanopticNet(cfg.model, SPACE.num_classes).to(device)
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    model = model.to(memory_format=memory_format)
    forward = torch.compile(model) if compile else model
    opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    batch = {k: v.to(device) for k, v in synthetic_batch(B, H, W).items()}
    batch["image"] = batch["image"].contiguous(memory_format=memory_format)
    weights = torch.ones(SPACE.num_classes, device=device)
    weights[0] = 0
    things = torch.as_tensor(SPACE.thing_mask(), device=device)
    if device.type == "cuda":
        autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp)
    else:
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cpu_bf16)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def train_step():
        with autocast:
            loss, _ = panoptic_loss(forward(batch["image"]), batch, weights, things)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        opt.zero_grad(set_to_none=True)

    for _ in range(3):  # warm-up: oneDNN / cuDNN pick and build their kernels per shape
        train_step()
    sync()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        train_step()
    sync()
    train_s, train_cpu = (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps
    train_mem = (
        torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else peak_rss_mib()
    )

    model.eval()
    evaluator = PanopticEvaluator(SPACE.num_classes, 0, SPACE.things, 15)

    @torch.no_grad()
    def eval_step():
        with autocast:
            out = forward(batch["image"])
        sem, inst = panoptic_from_outputs(
            out["semantic_logits"],
            out["center"],
            out["offset"],
            SPACE.things,
            mask=batch["mask"],
            xyz=batch["xyz"],
        )
        m = batch["mask"].cpu().numpy()
        sem, inst = sem.cpu().numpy(), inst.cpu().numpy()
        gs, gi = batch["semantic"].cpu().numpy(), batch["instance"].cpu().numpy()
        evaluator.add(
            [s[k] for s, k in zip(sem, m, strict=True)],
            [s[k] for s, k in zip(inst, m, strict=True)],
            [s[k] for s, k in zip(gs, m, strict=True)],
            [s[k] for s, k in zip(gi, m, strict=True)],
        )

    for _ in range(2):
        eval_step()
    sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        eval_step()
    sync()
    eval_s = (time.perf_counter() - t0) / steps
    return {
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "model": model_name,
        "parameters": count_parameters(model),
        "input": f"{B}x5x{H}x{W}",
        "amp": bool(amp and device.type == "cuda"),
        "cpu_bf16": cpu_bf16,
        "channels_last": channels_last,
        "compile": compile,
        "train_s_per_step": round(train_s, 4),
        "train_cpu_s_per_step": round(train_cpu, 4),
        "train_it_per_s": round(1 / train_s, 3),
        "eval_scans_per_s": round(B / eval_s, 2),
        "peak_memory_mib": round(train_mem if device.type == "cuda" else peak_rss_mib(), 1),
        "peak_memory_kind": "cuda max_memory_allocated"
        if device.type == "cuda"
        else "process max RSS",
        "threads": torch.get_num_threads(),
    }


def loss_parts(B: int, H: int, W: int, steps: int, shards: str | None = None) -> dict:
    """A CPU training step taken apart: forward, task loss, backward, optimizer (median ms),
    and the Lovasz loss alone, forward and backward from the network's logits (median ms).

    The batch is the synthetic one (three classes), or with ``shards`` the first training
    batch the loader makes of those stores (B crops W columns wide)."""
    from adaptlps.train import losses

    torch.manual_seed(0)
    cfg = TrainConfig(model=MODEL_PRESETS["cpu"])
    model = PanopticNet(cfg.model, SPACE.num_classes).to(memory_format=torch.channels_last)
    opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    if shards:
        from adaptlps.train.data import compute_stats, select_stores, train_loader, training_set

        data_cfg = TrainConfig(workers=0, batch_size=B, crop_width=W)
        stores = select_stores(data_cfg, shards)
        stats = compute_stats(stores.train, stores.space)
        data = training_set(stores.train, stats, stores.space, data_cfg)
        batch = next(iter(train_loader(data, None, data_cfg, 1, 1)))["source"]
    else:
        batch = {k: torch.as_tensor(v) for k, v in synthetic_batch(B, H, W).items()}
    batch["image"] = batch["image"].contiguous(memory_format=torch.channels_last)
    weights = torch.ones(SPACE.num_classes)
    weights[0] = 0
    things = torch.as_tensor(SPACE.thing_mask())

    def step() -> list[float]:
        t = [time.perf_counter()]
        out = model(batch["image"])
        t.append(time.perf_counter())
        loss, _ = panoptic_loss(out, batch, weights, things)
        t.append(time.perf_counter())
        loss.backward()
        t.append(time.perf_counter())
        opt.step()
        opt.zero_grad(set_to_none=True)
        t.append(time.perf_counter())
        return list(np.diff(t) * 1000)

    for _ in range(3):
        step()
    phases = np.median([step() for _ in range(steps)], axis=0)
    logits = model(batch["image"])["semantic_logits"].detach().requires_grad_(True)

    def lovasz() -> float:
        t = time.perf_counter()
        losses.lovasz_softmax(logits.softmax(1), batch["semantic"]).backward()
        return (time.perf_counter() - t) * 1000

    for _ in range(2):
        lovasz()
    return {
        "input": "x".join(map(str, batch["image"].shape)),
        **{
            f"{k}_ms": round(float(v), 1)
            for k, v in zip(("forward", "loss", "backward", "optimizer"), phases, strict=True)
        },
        "lovasz_fwd_bwd_ms": round(float(np.median([lovasz() for _ in range(steps)])), 1),
        "classes_present": int(torch.unique(batch["semantic"][batch["semantic"] > 0]).numel()),
        "threads": torch.get_num_threads(),
    }


def bench_loader(shards: str, workers: int, batches: int) -> dict:
    from adaptlps.train.data import ShardSet, compute_stats, select_stores, train_loader

    cfg = TrainConfig(workers=workers)
    stores = select_stores(cfg, shards)
    stats = compute_stats(stores.train, stores.space)
    data = ShardSet(stores.train, stats, stores.space, cfg.crop_width)
    loader = train_loader(data, None, cfg, max(len(data) // cfg.batch_size, 1), batches)
    it = iter(loader)
    next(it)  # worker start-up
    t0 = time.perf_counter()
    n = sum(len(b["source"]["image"]) for b in it)
    return {
        "loader_scans_per_s": round(n / max(time.perf_counter() - t0, 1e-9), 1),
        "workers": workers,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=sorted(MODEL_PRESETS), default="cpu")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--height", type=int, default=32)
    parser.add_argument("--widths", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--no-amp", action="store_true")
    parser.add_argument("--shards", default=None, help="also time the loader on these stores")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--cpu-options",
        action="store_true",
        help="CPU: also time each of 1 thread, channels_last, bf16 autocast and torch.compile",
    )
    parser.add_argument(
        "--loss-parts",
        action="store_true",
        help="CPU: a step's forward, loss, backward and optimizer, and the Lovasz loss alone",
    )
    args = parser.parse_args()
    if args.loss_parts:
        row = loss_parts(args.batch, args.height, args.widths[0], max(args.steps, 10), args.shards)
        print("  ".join(f"{k}={v}" for k, v in row.items()))
        return
    use_cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if use_cuda else "cpu")
    rows = [
        bench(args.model, device, args.batch, args.height, w, args.steps, not args.no_amp)
        for w in args.widths
    ]
    if args.cpu_options and device.type == "cpu":
        w = args.widths[0]
        for option in ("channels_last", "cpu_bf16", "compile"):
            rows.append(
                bench(
                    args.model,
                    device,
                    args.batch,
                    args.height,
                    w,
                    args.steps,
                    False,
                    **{option: True},
                )
            )
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        rows.append(bench(args.model, device, args.batch, args.height, w, args.steps, False))
        torch.set_num_threads(threads)
    if args.shards:
        rows.append(bench_loader(args.shards, args.workers, 20))
    for row in rows:
        print("  ".join(f"{k}={v}" for k, v in row.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
