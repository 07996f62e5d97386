"""Did a run learn? Weight movement, loss curves and the adaptation signals, from a run's record.

A learned component counts only when its run shows it learned. ``learning_report`` reads what
``train`` already keeps (the training curve of every logged loss in ``history``, and the
weights at the start and the end) and says, per part:

- ``weights``: the relative change ``||w1 - w0|| / ||w0||`` of the network and its largest
  single change (an optimiser whose steps are capped at lr x steps shows here);
- ``losses``: each logged term's start and end on the training curve (the means of the first
  and the last fifth of its points: tenths of an epoch, or epochs in older records) and its
  relative change; a term is *flat* when it moved by less than ``flat_tolerance`` of its start;
- ``adaptation``: the adaptation terms of the method (OT, IMN, GCA) with their own verdict (a
  term counts when it fell by ``flat_tolerance`` or more; flat or rising is not learned), the OT
  plan's mass, and UDABP's domain-classifier accuracy (``above chance`` when its best epoch mean
  exceeds 0.5 by ``chance_margin``; its start and end on the curve show it driven back).

Nothing here reads labels of any split; it only summarises the training record.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

# Adaptation terms per method, as adapt.py logs them, that must fall for the adaptation to count.
# UDABP's domain loss is adversarial (it rises as the features align): its evidence is the
# domain classifier's accuracy above chance instead.
ADAPTATION_TERMS = {
    "adaptlps": ("ot", "imn"),
    "gca": ("gca",),
    "udabp": (),
}
NOT_LOSSES = (
    "ot_mass",
    "ot_iters",
    "ot_float64_retry",
    "domain_acc",
    "grl_lambda",
    "task",
    "adapt",
)


def weight_change(before: Mapping[str, torch.Tensor], after: Mapping[str, torch.Tensor]) -> dict:
    """Relative L2 change and largest absolute change over the floating-point parameters.

    Args:
        before, after: state dicts (or ``named_parameters`` dicts) of the same network.
    """
    num = den = 0.0
    largest = 0.0
    for name, w0 in before.items():
        if name not in after or not torch.is_floating_point(w0):
            continue
        if name.endswith(("running_mean", "running_var")):
            continue  # statistics, not learned weights
        d = (after[name].detach().float().cpu() - w0.detach().float().cpu()).reshape(-1)
        num += float(d.pow(2).sum())
        den += float(w0.detach().float().pow(2).sum())
        if d.numel():
            largest = max(largest, float(d.abs().max()))
    return {"relative": math.sqrt(num / den) if den > 0 else 0.0, "largest": largest}


def loss_curves(history: Sequence[Mapping], flat_tolerance: float = 0.05) -> dict:
    """Where every logged training term started and ended, and whether it moved.

    The points are the runs' training curves (``train_curve``: means over a tenth of an epoch),
    or the epoch means where a record has none. ``first`` and ``last`` are the means of the first
    and the last fifth of the points (at least one each), so that one noisy window decides
    nothing.
    """
    points = _points(history)
    if not points:
        return {}
    names = [
        k for k in points[0] if k not in NOT_LOSSES and k != "step" and not k.startswith("ot_n")
    ]
    out = {}
    for name in names:
        values = [float(p[name]) for p in points if p.get(name) is not None]
        if not values:
            continue
        first, last = _ends(values)
        change = (last - first) / abs(first) if first else 0.0
        out[name] = {
            "first": first,
            "last": last,
            "change": change,
            "flat": abs(change) < flat_tolerance or len(values) < 2,
            "points": len(values),
        }
    return out


def _points(history: Sequence[Mapping]) -> list[Mapping]:
    curve = [p for h in history for p in h.get("train_curve") or ()]
    return curve or [h["train"] for h in history if h.get("train")]


def _ends(values: Sequence[float]) -> tuple[float, float]:
    k = max(1, len(values) // 5)
    return sum(values[:k]) / k, sum(values[-k:]) / k


def learning_report(
    method: str,
    history: Sequence[Mapping],
    before: Mapping[str, torch.Tensor],
    after: Mapping[str, torch.Tensor],
    flat_tolerance: float = 0.05,
    chance_margin: float = 0.05,
) -> dict:
    """The learned-ness summary of one run (see the module docstring)."""
    curves = loss_curves(history, flat_tolerance)
    report: dict = {"weights": weight_change(before, after), "losses": curves}
    terms = ADAPTATION_TERMS.get(method, ())
    adaptation = {t: curves[t] for t in terms if t in curves}
    epochs = [h.get("train", {}) for h in history if h.get("train")]
    points = _points(history)
    if any("ot_mass" in p for p in points):
        first, last = _ends([float(p["ot_mass"]) for p in points if "ot_mass" in p])
        adaptation["ot_mass"] = {"first": first, "last": last}
    if any("domain_acc" in e for e in epochs):
        # Above chance on an epoch mean (a window's mean is too noisy to take the best of);
        # where it started and ended on the curve.
        best = max(float(e["domain_acc"]) for e in epochs if "domain_acc" in e)
        first, last = _ends([float(p["domain_acc"]) for p in points if "domain_acc" in p])
        adaptation["domain_acc"] = {
            "first": first,
            "best": best,
            "last": last,
            "above_chance": best > 0.5 + chance_margin,
        }
    if method in ADAPTATION_TERMS:
        # A term counts as learned when it fell by at least the tolerance: flat or rising is not.
        stalled = [t for t in terms if t in curves and curves[t]["change"] > -flat_tolerance]
        adaptation["flat_terms"] = stalled
        adaptation["learned"] = not stalled and (
            "domain_acc" not in adaptation or adaptation["domain_acc"]["above_chance"]
        )
        report["adaptation"] = adaptation
    return report


def format_report(report: Mapping) -> str:
    """A few lines for the console and the demo."""
    w = report["weights"]
    lines = [f"weights moved {100 * w['relative']:.1f}% (largest change {w['largest']:.4f})"]
    for name, c in report.get("losses", {}).items():
        tag = "  FLAT" if c["flat"] else ""
        lines.append(
            f"  {name:>8}: {c['first']:.4f} -> {c['last']:.4f} ({100 * c['change']:+.0f}%){tag}"
        )
    a = report.get("adaptation")
    if a is not None:
        if "ot_mass" in a:
            lines.append(
                f"  OT plan mass {a['ot_mass']['first']:.3f} -> {a['ot_mass']['last']:.3f}"
            )
        if "domain_acc" in a:
            d = a["domain_acc"]
            lines.append(
                f"  domain classifier accuracy {d['first']:.2f} -> best {d['best']:.2f} -> "
                f"{d['last']:.2f} ({'above' if d['above_chance'] else 'AT'} chance)"
            )
        verdict = (
            "learned"
            if a["learned"]
            else f"DID NOT LEARN (did not fall: {a['flat_terms']})"
            if a["flat_terms"]
            else "DID NOT LEARN (domain classifier at chance)"
        )
        lines.append(f"  adaptation: {verdict}")
    return "\n".join(lines)
