"""The paper's tables from the evaluations a benchmark wrote (pure functions over their metrics).

Every table takes ``lookup(run_name, eval_name) -> metrics | None`` (the ``metrics`` of an
``adaptlps-eval`` JSON, values in [0, 1]) and returns Markdown. A missing evaluation shows as
"n/a", so a partial benchmark still reports what it has. Numbers are percentages with one
decimal; with several seeds, mean ± standard deviation (sample, n - 1).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from adaptlps.bench.plan import ADAPTING, Plan
from adaptlps.shared.labels import SEM13

__all__ = [
    "PANOPTIC",
    "file_lookup",
    "gap_apart",
    "gap_closed",
    "gap_parts",
    "gap_summary",
    "mean_std",
    "table1",
    "table2",
    "table3",
    "table4",
    "value",
]

Lookup = Callable[[str, str], dict | None]
PANOPTIC = ("PQ", "SQ", "RQ", "PQ_th", "SQ_th", "RQ_th", "PQ_st", "SQ_st", "RQ_st", "mIoU")
HEADER = {"PQ_th": "PQ<sup>Th</sup>", "SQ_th": "SQ<sup>Th</sup>", "RQ_th": "RQ<sup>Th</sup>"}
HEADER |= {k.replace("_th", "_st"): v.replace("Th", "St") for k, v in HEADER.items()}
METHOD_NAMES = {
    "source-only": "No adaptation",
    "gca": "GCA",
    "udabp": "UDABP",
    "adaptlps": "AdaptLPS",
    "oracle": "Target oracle",
}


def file_lookup(runs_dir: Path) -> Lookup:
    """A lookup reading ``<runs_dir>/<run>/eval-<name>.json``."""

    def lookup(run: str, name: str) -> dict | None:
        path = Path(runs_dir) / run / f"eval-{name}.json"
        if not path.exists():
            return None
        return json.loads(path.read_text())["metrics"]

    return lookup


def value(metrics: dict | None, key: str) -> float:
    """One metric of an evaluation (NaN when the evaluation or the value is missing)."""
    if metrics is None:
        return math.nan
    v = metrics.get(key)
    return math.nan if v is None else float(v)


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample standard deviation, count) of the finite values (NaN when none)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan, int(v.size)


def fmt(values: Sequence[float]) -> str:
    """One cell: ``12.3`` for one value, ``12.3 ± 0.4`` for several, ``n/a`` for none (x100)."""
    mean, std, n = mean_std(values)
    if n == 0:
        return "n/a"
    return f"{100 * mean:.1f}" if n == 1 else f"{100 * mean:.1f} ± {100 * std:.1f}"


def gap_closed(method: float, baseline: float, oracle: float) -> float:
    """(method - no adaptation) / (oracle - no adaptation); NaN when the gap is not positive."""
    gap = oracle - baseline
    if not (math.isfinite(method) and math.isfinite(gap)) or gap <= 1e-9:
        return math.nan
    return (method - baseline) / gap


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    align = ["---"] + ["---:"] * (len(header) - 1)
    return "\n".join([_row(header), _row(align), *(_row(r) for r in rows)])


def table1(plan: Plan, lookup: Lookup) -> str:
    """Table I: PQ of a model trained on one dataset's own scans, tested on each dataset."""
    rows = []
    for run in plan.tagged("table1"):
        source = run.tags[1]
        for ev in run.evals:
            kind = "in-domain" if ev.dataset == source else "cross-domain"
            rows.append([source, ev.dataset, kind, fmt([value(lookup(run.name, ev.name), "PQ")])])
    return _table(["Source", "Target", "", "PQ"], rows)


def _seeds(plan: Plan, pair: str, method: str) -> list[str]:
    return [r.name for r in plan.tagged("table2", pair, method)]


def _metric_values(lookup: Lookup, runs: Sequence[str], ev: str, key: str) -> list[float]:
    return [value(lookup(r, ev), key) for r in runs]


def _mean_pq(lookup: Lookup, runs: Sequence[str], ev: str = "target") -> float:
    return mean_std(_metric_values(lookup, runs, ev, "PQ"))[0]


def _oracle_runs(plan: Plan, target: str) -> list[str]:
    return [r.name for r in plan.tagged("oracle", target)]


def _matched_runs(plan: Plan, pair: str) -> list[str]:
    return [r.name for r in plan.tagged("matched", pair)]


MATCHED_LABEL = "Source scenes, target sensor"


def table2(plan: Plan, lookup: Lookup, pair: str) -> str:
    """Table II for one pair: every method's panoptic metrics, the oracle and the gap closed.

    With a sensor-matched control in the plan, its row (the source's scenes recorded by the
    target's sensor) and the share of the sensor gap closed: (method - no adaptation) /
    (sensor-matched - no adaptation).
    """
    target = next(p.target for p in plan.config.pairs if p.name == pair)
    oracle = _oracle_runs(plan, target)
    matched = _matched_runs(plan, pair)
    so = _seeds(plan, pair, "source-only")
    entries = [
        ("No adaptation", so, "target"),
        ("No adaptation + PDC-Lite", so, "target-pdc-lite"),
        ("GCA", _seeds(plan, pair, "gca"), "target"),
        ("UDABP", _seeds(plan, pair, "udabp"), "target"),
        ("AdaptLPS", _seeds(plan, pair, "adaptlps"), "target"),
        (
            ("AdaptLPS without PDC-Lite", _seeds(plan, pair, "adaptlps"), "target-no-calibration")
            if plan.config.adapt_calibrates
            else ("AdaptLPS + PDC-Lite", _seeds(plan, pair, "adaptlps"), "target-pdc-lite")
        ),
        *([(MATCHED_LABEL, matched, "target")] if matched else []),
        ("Target oracle", oracle, "target"),
    ]
    base, top = _mean_pq(lookup, so), _mean_pq(lookup, oracle)
    sensor_top = _mean_pq(lookup, matched) if matched else math.nan
    rows = []
    for label, runs, ev in entries:
        cells = [label] + [fmt(_metric_values(lookup, runs, ev, k)) for k in PANOPTIC]
        pq = _mean_pq(lookup, runs, ev)
        no_gap = label.startswith(("No adaptation", "Target oracle"))
        cells.append("" if no_gap else _percent(gap_closed(pq, base, top)))
        if matched:
            no_gap = no_gap or label == MATCHED_LABEL
            cells.append("" if no_gap else _percent(gap_closed(pq, base, sensor_top)))
        rows.append(cells)
    header = ["Method", *(HEADER.get(k, k) for k in PANOPTIC), "gap closed"]
    if matched:
        header.append("sensor gap closed")
    return _table(header, rows)


def _percent(share: float) -> str:
    return "n/a" if math.isnan(share) else f"{100 * share:.0f}%"


def pdc_lite_effect(plan: Plan, lookup: Lookup) -> dict[str, dict[str, tuple[float, float]]]:
    """Pair -> {"no adaptation", "adaptlps"} -> (PQ without, PQ with PDC-Lite), seed means.

    Also "control no adaptation" and "control adaptlps": the same on the pair's virtual
    validation scans, PDC-Lite calibrated on its virtual training scans (first seed only).
    """
    out = {}
    for pair in plan.config.pairs:
        so, ours = _seeds(plan, pair.name, "source-only"), _seeds(plan, pair.name, "adaptlps")
        out[pair.name] = {
            "no adaptation": (_mean_pq(lookup, so), _mean_pq(lookup, so, "target-pdc-lite")),
            "adaptlps": (
                _mean_pq(lookup, ours, "target-no-calibration"),
                _mean_pq(lookup, ours, "target-pdc-lite"),
            ),
        }
        for name, runs in (("no adaptation", so), ("adaptlps", ours)):
            out[pair.name][f"control {name}"] = (
                _mean_pq(lookup, runs, "virtual"),
                _mean_pq(lookup, runs, "virtual-pdc-lite"),
            )
    return out


def gap_summary(plan: Plan, lookup: Lookup) -> dict[str, dict[str, float]]:
    """Pair -> method -> gap closed (PQ means), for the verdict and its figure."""
    out = {}
    for pair in plan.config.pairs:
        base = _mean_pq(lookup, _seeds(plan, pair.name, "source-only"))
        top = _mean_pq(lookup, _oracle_runs(plan, pair.target))
        out[pair.name] = {
            m: gap_closed(_mean_pq(lookup, _seeds(plan, pair.name, m)), base, top) for m in ADAPTING
        }
    return out


def gap_parts(plan: Plan, lookup: Lookup) -> dict[str, dict[str, float]]:
    """Pair -> the PQ means that split its gap, for the pairs with a sensor-matched control.

    Keys: "no adaptation", "sensor-matched", "oracle", then every adapting method's; and
    "sensor share", the part of the gap the sensor-matched control closes ((sensor-matched - no
    adaptation) / (oracle - no adaptation)): what removing the sensor gap alone reaches, the
    rest being the scenes' (the source's worlds against the target's).
    """
    out = {}
    for pair in plan.config.pairs:
        matched = _matched_runs(plan, pair.name)
        if not matched:
            continue
        parts = {
            "no adaptation": _mean_pq(lookup, _seeds(plan, pair.name, "source-only")),
            "sensor-matched": _mean_pq(lookup, matched),
            "oracle": _mean_pq(lookup, _oracle_runs(plan, pair.target)),
        }
        parts |= {m: _mean_pq(lookup, _seeds(plan, pair.name, m)) for m in ADAPTING}
        parts["sensor share"] = gap_closed(
            parts["sensor-matched"], parts["no adaptation"], parts["oracle"]
        )
        out[pair.name] = parts
    return out


def gap_apart(plan: Plan, lookup: Lookup) -> str:
    """The gap taken apart, per pair with a sensor-matched control (first seed; PQ, %).

    On the source's own scenes as the target's sensor records them (the control's validation
    scans: no scene gap left), no adaptation and AdaptLPS (as trained, no PDC-Lite) against the
    control itself, and the share of that, the sensor's gap alone, that AdaptLPS closes; then
    the same models on the target, with the oracle and the share of the whole gap that the
    sensor is. Empty when no pair has a control.
    """
    first = plan.config.seeds[0]
    rows = []
    for pair in plan.config.pairs:
        matched = _matched_runs(plan, pair.name)
        if not matched:
            continue
        so = [f"{pair.name}/source-only/s{first}"]
        ours = [f"{pair.name}/adaptlps/s{first}"]
        oracle = _oracle_runs(plan, pair.target)
        on = {k: _mean_pq(lookup, r, "matched") for k, r in (("so", so), ("ours", ours))}
        on["matched"] = _mean_pq(lookup, matched, "matched")
        at = {
            "so": _mean_pq(lookup, so),
            "ours": _mean_pq(lookup, ours, "target-no-calibration"),
            "matched": _mean_pq(lookup, matched),
            "oracle": _mean_pq(lookup, oracle),
        }
        rows.append(
            [
                pair.name,
                *(_pq(on[k]) for k in ("so", "ours", "matched")),
                _percent(gap_closed(on["ours"], on["so"], on["matched"])),
                *(_pq(at[k]) for k in ("so", "ours", "matched", "oracle")),
                _percent(gap_closed(at["matched"], at["so"], at["oracle"])),
            ]
        )
    if not rows:
        return ""
    header = [
        "pair",
        "source scenes: no adaptation",
        "AdaptLPS",
        "sensor-matched",
        "AdaptLPS closes",
        "target: no adaptation",
        "AdaptLPS",
        "sensor-matched",
        "oracle",
        "the sensor's share of the gap",
    ]
    return _table(header, rows)


def _pq(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{100 * v:.1f}"


def table3(plan: Plan, lookup: Lookup) -> str:
    """Table III: 13-class IoU and mIoU of the semantic-only variant."""
    names = SEM13.names[1:]
    rows = []
    for run in plan.tagged("table3"):
        m = lookup(run.name, "target")
        classes = (m or {}).get("classes", {})
        cells = [METHOD_NAMES[run.tags[1]]]
        cells += [fmt([value(classes.get(n), "IoU")]) for n in names]
        cells.append(fmt([value(m, "mIoU")]))
        rows.append(cells)
    return _table(["Method", *names, "mIoU"], rows)


# name, (PC, IMN, PDC-Lite, MS-FSOT, IAS), (run kind, evaluation); a PDC-Lite flag of None is
# the adapting runs' own (BenchmarkConfig.adapt_calibrates).
ABLATION = (
    ("M1", (0, 0, 0, 0, 0), ("ablation-M1", "target")),
    ("M2", (1, 0, 0, 0, 0), ("source-only", "target")),
    ("M3", (1, 1, 0, 0, 0), ("ablation-M3", "target")),
    ("M4", (1, 1, 1, 0, 0), ("ablation-M3", "target-pdc-lite")),
    ("M5", (1, 1, None, 1, 0), ("ablation-M5", "target")),
    ("M6", (1, 1, None, 1, 1), ("adaptlps", "target")),
    ("M6, IMN end to end", (1, 1, None, 1, 1), ("ablation-M6-imn-e2e", "target")),
    ("M6, target forward without gradient", (1, 1, None, 1, 1), ("ablation-M6-nograd", "target")),
)


def table4(plan: Plan, lookup: Lookup) -> str:
    """Table IV: the ablation M1-M6 on the main pair, mean ± std over the seeds."""
    pair = plan.config.main_pair.name
    rows = []
    for name, flags, (kind, ev) in ABLATION:
        runs = [f"{pair}/{kind}/s{seed}" for seed in plan.config.seeds]
        flags = [plan.config.adapt_calibrates if f is None else f for f in flags]
        cells = [name, *("✓" if f else "" for f in flags)]
        cells += [fmt(_metric_values(lookup, runs, ev, k)) for k in PANOPTIC[:-1]]
        rows.append(cells)
    header = ["Model", "PC", "IMN", "PDC-Lite", "MS-FSOT", "IAS"]
    header += [HEADER.get(k, k) for k in PANOPTIC[:-1]]
    return _table(header, rows)
