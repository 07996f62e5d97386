"""Where a checkpoint loses thing PQ: semantics, centres or offsets, by putting ground truth in.

For every combination of the network's three outputs and their ground-truth stand-ins (one-hot
semantics, the Gaussian centre targets, the offset targets of ``data.instance_targets``), the
same post-processing (``panoptic_from_outputs`` with the run's threshold, kernel and merge
radius) and the same evaluator score the scans of one split. The row with every part predicted
is the model; a part whose ground truth lifts PQ_th most is where things are lost. Also printed:
the offsets' mean L1 error on instance pixels against predicting zero, and the heatmap's value
at the true centres.

Scored on the valid pixels of the range images (the run's own evaluation scores every 3D
point, so its numbers differ slightly). Nothing here trains or selects a model.

    python benchmarks/bench_panoptic_parts.py runs/oracle/best.pt shards/
    python benchmarks/bench_panoptic_parts.py runs/a/best.pt shards/ --merge-radius 0 1 2
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch
import torch.nn.functional as F

from adaptlps.shared.jsonio import write_json
from adaptlps.train.data import ShardSet, find_stores, training_set
from adaptlps.train.evaluate import load_for_evaluation
from adaptlps.train.metrics import PanopticEvaluator
from adaptlps.train.model import autocast, memory_format
from adaptlps.train.postprocess import panoptic_from_outputs

PARTS = ("semantics", "centres", "offsets")


def parts_table(m, shards: ShardSet, merge_radius: float, batch_size: int = 4) -> dict:
    """PQ of every (predicted | ground truth) combination of the three outputs, and diagnostics.

    Args:
        m: ``load_for_evaluation``'s model; shards: a ShardSet with ``targets=True``.

    Returns:
        ``{"rows": [{"ground_truth": [parts], "PQ", "PQ_th", "PQ_st", "mIoU"}], "offset_l1",
        "offset_l1_zero", "centre_heat_median", "centre_heat_above_threshold"}``.
    """
    cfg, space = m.cfg, m.space
    things = space.thing_mask()
    combos = list(itertools.product((False, True), repeat=3))
    evaluators = {
        c: PanopticEvaluator(
            space.num_classes, space.ignore_index, space.things, cfg.eval_min_points, space.names
        )
        for c in combos
    }
    errors, zeros, heat_at_peaks = [], [], []
    m.model.eval()
    for start in range(0, len(shards), batch_size):
        items = [shards.load(i) for i in range(start, min(start + batch_size, len(shards)))]
        b = {k: torch.as_tensor(np.stack([it[k] for it in items])) for k in items[0]}
        image = b["image"].to(m.device).contiguous(memory_format=memory_format(cfg))
        with torch.no_grad(), autocast(cfg, m.device):
            if m.adapter is not None:
                image = m.adapter.prepare_target(image)
            out = {k: v.float().cpu() for k, v in m.model(image).items() if k != "features"}
        mask = b["mask"]
        one_hot = F.one_hot(b["semantic"], space.num_classes).permute(0, 3, 1, 2).float()
        truth = {
            "semantics": torch.where(mask[:, None], one_hot * 10.0, out["semantic_logits"]),
            "centres": b["center"],
            "offsets": b["offset"],
        }
        predicted = {
            "semantics": out["semantic_logits"],
            "centres": out["center"],
            "offsets": out["offset"],
        }
        on_instance = torch.as_tensor(things)[b["semantic"]] & (b["instance"] > 0) & mask
        errors.append((out["offset"] - b["offset"]).abs().sum(1)[on_instance].numpy())
        zeros.append(b["offset"].abs().sum(1)[on_instance].numpy())
        heat_at_peaks.append(out["center"][(b["center"] == 1.0) & mask[:, None]].numpy())
        for combo in combos:
            parts = [truth[p] if gt else predicted[p] for p, gt in zip(PARTS, combo, strict=True)]
            sem, inst = panoptic_from_outputs(
                *parts,
                space.things,
                cfg.center_threshold,
                cfg.nms_kernel,
                cfg.top_k,
                mask=mask,
                ignore_index=space.ignore_index,
                xyz=b["xyz"],
                merge_radius=merge_radius,
            )
            preds_s, preds_i, gts_s, gts_i = [], [], [], []
            for j in range(len(sem)):
                valid = mask[j].numpy()
                gs = b["semantic"][j].numpy()[valid]
                preds_s.append(sem[j].numpy()[valid])
                preds_i.append(inst[j].numpy()[valid])
                gts_s.append(gs)
                gts_i.append(np.where(things[gs], b["instance"][j].numpy()[valid], 0))
            evaluators[combo].add(preds_s, preds_i, gts_s, gts_i)
    rows = []
    for combo in combos:
        r = evaluators[combo].compute()
        rows.append(
            {
                "ground_truth": [p for p, gt in zip(PARTS, combo, strict=True) if gt],
                **{k: r[k] for k in ("PQ", "PQ_th", "PQ_st", "mIoU")},
            }
        )
    heat = np.concatenate(heat_at_peaks)
    return {
        "rows": rows,
        "offset_l1": float(np.concatenate(errors).mean()),
        "offset_l1_zero": float(np.concatenate(zeros).mean()),
        "centre_heat_median": float(np.median(heat)) if heat.size else float("nan"),
        "centre_heat_above_threshold": float((heat > cfg.center_threshold).mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("shards")
    parser.add_argument("--split", default="val")
    parser.add_argument("--role", choices=("target", "source"), default="target")
    parser.add_argument(
        "--merge-radius", type=float, nargs="+", default=None, help="default: the run's"
    )
    parser.add_argument("--json", default=None, help="also write the tables here")
    args = parser.parse_args()
    m = load_for_evaluation(args.checkpoint, args.shards, "auto", args.role, workers=0)
    stores = find_stores(m.cfg, args.shards, args.role, args.split)
    shards = training_set(stores, m.stats, m.space, m.cfg)  # its targets, as the run made them
    radii = args.merge_radius if args.merge_radius is not None else [m.cfg.center_merge_m]
    results = {}
    for radius in radii:
        table = parts_table(m, shards, radius)
        results[f"{radius:g}"] = table
        print(
            f"merge radius {radius:g} m: offset L1 {table['offset_l1']:.3f} m on instance pixels "
            f"(zero: {table['offset_l1_zero']:.3f}); heatmap at true centres median "
            f"{table['centre_heat_median']:.3f}, {table['centre_heat_above_threshold']:.0%} "
            f"above the threshold"
        )
        print(f"  {'ground truth in place of':<34} {'PQ':>6} {'PQ_th':>6} {'PQ_st':>6} {'mIoU':>6}")
        for row in table["rows"]:
            name = " + ".join(row["ground_truth"]) or "nothing (the model)"
            values = " ".join(f"{100 * row[k]:6.1f}" for k in ("PQ", "PQ_th", "PQ_st", "mIoU"))
            print(f"  {name:<34} {values}")
    if args.json:
        write_json(args.json, {"checkpoint": args.checkpoint, "tables": results})


if __name__ == "__main__":
    main()
