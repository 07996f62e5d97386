"""reports/benchmark.md: the tables, measurements and figures of a benchmark run, in one page.

Everything in it is read from what the run wrote under runs_dir (evaluations, metrics logs,
timings, the extra measurements); nothing is typed in. The page is rebuilt from those files by
``adaptlps-benchmark report`` at any time, also from a partial run (missing numbers read "n/a").
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import platform
from pathlib import Path

import numpy as np

from adaptlps.bench import figures, tables
from adaptlps.bench.plan import BASELINES, COMPARED, Plan
from adaptlps.shared.errors import DataError
from adaptlps.shared.jsonio import write_json
from adaptlps.shared.labels import CHALLENGE16

__all__ = ["calibration_evaluations", "slowed_runs", "write_report"]


def _read_json(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def _records(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a run killed while writing its last line
    return out


def _machine() -> str:
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{platform.machine()} {platform.processor() or ''} with {os.cpu_count()} CPU cores, "
        f"{gpu}; Python {platform.python_version()}, torch {torch.__version__}"
    ).replace("  ", " ")


def _store_sizes(stores: list, plan: Plan) -> list[str]:
    lines = []
    names = {p.source for p in plan.config.pairs} | {p.target for p in plan.config.pairs}
    for s in sorted(stores, key=lambda s: str(s.path)):
        a = s.attrs
        owner = a.get("dataset") if s.role != "virtual" else a.get("source_dataset")
        if owner not in names or not a.get("pose_corrected", True):
            continue
        sensor = a.get("sensor", {})
        lines.append(
            f"`{s.path.parent.name}/{s.path.name}`: {s.n_scans} scans, "
            f"{len(sensor.get('elevations_deg', [])) or '?'} x {sensor.get('width', '?')}"
        )
    return lines


def _run_commits(runs_dir: Path, plan) -> list[str]:
    # The commits that trained the finished runs (their result.json), short form.
    shas = set()
    for run in plan.runs:
        path = runs_dir / run.name / "result.json"
        if path.exists():
            shas.add(json.loads(path.read_text()).get("git_sha") or "unknown")
    return sorted(s[:10] for s in shas)


def _store_commits(stores: list) -> list[str]:
    # The commits that wrote the shard stores (their provenance attrs), short form.
    shas = {s.attrs.get("provenance", {}).get("git_sha") for s in stores}
    return sorted((sha or "unknown")[:10] for sha in shas)


def input_statistics(path: Path, max_scans: int = 20) -> dict[str, float] | None:
    """Share of pixels with a return and mean range, z and intensity over them, of a store.

    Evenly spaced scans (at most ``max_scans``); None when the store is missing.
    """
    from adaptlps.shared.store import open_shards

    try:
        group, info = open_shards(path)
    except DataError:
        return None
    picks = np.unique(np.linspace(0, info.n_scans - 1, min(max_scans, info.n_scans)).astype(int))
    mask = group["mask"].get_orthogonal_selection((picks, slice(None), slice(None)))
    image = group["range_image"].get_orthogonal_selection((picks,) + (slice(None),) * 3)
    hits = [image[:, c][mask] for c in (0, 3, 4)]  # range, z, intensity
    return {
        "returns": float(mask.mean()),
        "range_m": float(hits[0].mean()) if mask.any() else math.nan,
        "z_m": float(hits[1].mean()) if mask.any() else math.nan,
        "intensity": float(hits[2].mean()) if mask.any() else math.nan,
    }


def _names(pairs: list[str]) -> str:
    return ", ".join(pairs) if pairs else "none"


# The largest PQ change (a fraction) of PDC-Lite's control that the report calls next to nothing.
CONTROL_TOLERANCE = 0.01


def _pdc_lite_section(plan: Plan, lookup, shards_dir: Path) -> list[str]:
    # What PDC-Lite does per pair, beside how far the target's inputs sit from the virtual scans'
    # (the first batch norm sees exactly these channels).
    effect = tables.pdc_lite_effect(plan, lookup)
    parts = _pdc_lite_parts(plan.config.runs_dir)
    rows = []
    for pair in plan.config.pairs:
        virtual = input_statistics(shards_dir / pair.name / "virtual-train.zarr")
        target = input_statistics(shards_dir / pair.target / "target-val.zarr")
        if virtual is None or target is None:
            continue
        e = effect[pair.name]
        cells = [
            f"{100 * virtual['returns']:.0f}% / {100 * target['returns']:.0f}%",
            f"{virtual['range_m']:.1f} / {target['range_m']:.1f}",
            f"{virtual['z_m']:.2f} / {target['z_m']:.2f}",
            f"{virtual['intensity']:.3f} / {target['intensity']:.3f}",
        ]
        for key in ("no adaptation", "adaptlps", "control no adaptation", "control adaptlps"):
            without, with_ = e[key]
            cells.append(
                "n/a"
                if math.isnan(without) or math.isnan(with_)
                else f"{100 * without:.1f} -> {100 * with_:.1f}"
            )
        rows.append(f"| {pair.name} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    models = ("no adaptation", "adaptlps")
    helps_both = [p for p, e in effect.items() if all(e[k][1] > e[k][0] for k in models)]
    hurts_ours = [p for p, e in effect.items() if e["adaptlps"][1] < e["adaptlps"][0]]
    moves = [
        abs(e[f"control {k}"][1] - e[f"control {k}"][0])
        for e in effect.values()
        for k in models
        if not any(math.isnan(x) for x in e[f"control {k}"])
    ]
    control = "The control (PDC-Lite on the virtual scans) has not run."
    if moves:
        control = (
            "The control, PDC-Lite calibrated on the virtual training scans and evaluated on the "
            "virtual validation scans (the domain the models were trained on; first seed), moves "
            f"PQ by at most {100 * max(moves):.1f} points: "
        ) + (
            "the recalibration itself changes next to nothing, so what it does on the target "
            "comes from the target's statistics."
            if max(moves) <= CONTROL_TOLERANCE
            else "more than the recalibration should on its own training domain (the running "
            "statistics of training and the recalibrated ones differ), so part of its effect on "
            "the target is not the target's."
        )
    return [
        "## PDC-Lite and the input statistics",
        "",
        "PDC-Lite replaces the first batch norm's source statistics with the target's, taken "
        "over the target training scans cropped and flipped as the run's training crops and "
        "flips its scans (`data.calibration_loader`: a crop that does not wrap around holds the "
        "columns behind the sensor less often than whole scans do). The table sets its effect "
        "on PQ beside the inputs that layer sees: virtual training scans against real target "
        "validation scans (20 scans each; means over pixels with a return).",
        "",
        "| pair | returns | range (m) | z (m) | intensity | PQ no adaptation: without -> with "
        "PDC-Lite | PQ AdaptLPS: without -> with PDC-Lite | control, virtual val: no "
        "adaptation | control: AdaptLPS |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"PDC-Lite raises PQ for both models on: {_names(helps_both)}; it lowers AdaptLPS's "
        f"PQ on: {_names(hurts_ours)}. It is meant to remove a sensor gap in these statistics; "
        "here they differ by scene as well (the kitti-style world is suburban, the others "
        "urban)"
        + (
            "; the last table of this section takes its change apart."
            if parts
            else ", and the cause of the drops is not isolated."
        )
        + " PQ counts a segment only above 0.5 IoU, so a drop to 0 means no segment matched, not "
        "that nothing was recognised (compare mIoU in Table II).",
        "",
        control,
        "",
        *parts,
    ]


def _pdc_lite_parts(runs_dir: Path) -> list[str]:
    # benchmarks/bench_pdc_lite.py's numbers (extra/pdc_lite.json): the first batch norm's mean
    # and variance from PDC-Lite apart, and PDC-Lite without the target's far returns.
    results = _read_json(runs_dir / "extra" / "pdc_lite.json")
    if not results:
        return []
    keys = (
        "none",
        "pdc-lite",
        "pdc-lite mean only",
        "pdc-lite variance only",
        "pdc-lite without far returns",
    )
    rows, var_down, far_up, far_down = [], [], [], []
    ratios: dict[bool, list[float]] = {True: [], False: []}  # adapting model or not
    for r in results:
        name = Path(r["checkpoint"]).parent.as_posix().split(f"{runs_dir.name}/")[-1]
        pq = {k: 100 * r["pq"][k]["PQ"] for k in keys}
        v = r["variance_ratio"]
        ratios["/adaptlps/" in f"/{name}/"].append(v["median"])
        rows.append(
            f"| `{name}` | {v['median']:.2f} [{v['min']:.2f}, {v['max']:.2f}] "
            f"| {r['mean_shift_median']:.2f} | {100 * r['far_share_of_target_returns']:.1f}% | "
            + " | ".join(f"{pq[k]:.1f}" for k in keys)
            + " |"
        )
        if pq["pdc-lite variance only"] <= pq["none"] - 1.0:
            var_down.append(f"`{name}`")
        if pq["pdc-lite without far returns"] >= pq["pdc-lite"] + 1.0:
            far_up.append(f"`{name}`")
        elif pq["pdc-lite without far returns"] <= pq["pdc-lite"] - 1.0:
            far_down.append(f"`{name}`")

    def spread(x: list[float]) -> str:
        return f"{min(x):.2f}-{max(x):.2f}" if x else "n/a"

    quantile = 100 * results[0].get("far_quantile", 0.99)
    return [
        "PDC-Lite's change taken apart (`benchmarks/bench_pdc_lite.py`, first-seed models, "
        "target validation PQ): the first batch norm's variance ratio PDC-Lite / training over "
        "its channels (median [min, max]), its mean's shift (median, in training standard "
        "deviations), the share of target returns farther than the training scans' "
        f"{quantile:g}th range percentile (far returns: a static map aggregated from the "
        "source does not reach them, so the virtual scans have none), then PQ with the first "
        "batch norm's statistics from training, from PDC-Lite, its mean only, its variance "
        "only, and from PDC-Lite computed without the far returns.",
        "",
        "| model | variance ratio | mean shift | far returns | none | PDC-Lite | mean only "
        "| variance only | without far returns |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        "The first batch norm's variance ratio (median over channels) is "
        f"{spread(ratios[True])} for the AdaptLPS models and {spread(ratios[False])} for the "
        "others: where it is near 1, training on the target already gave that layer the "
        "target's statistics and PDC-Lite has little left to change. PDC-Lite's variance "
        f"alone lowers PQ by 1 or more below no calibration on: {_names(var_down)}. Leaving "
        "the far returns out of the calibration raises PQ over PDC-Lite's by 1 or more on: "
        f"{_names(far_up)}; lowers it by 1 or more on: {_names(far_down)}.",
        "",
    ]


def _step_times(plan: Plan, runs_dir: Path) -> dict[str, float]:
    # Seconds per training step (steps alone, no evaluation) per method, main pair: the median
    # over the seeds, so that one run slowed by another job on the machine does not set it.
    main = plan.config.main_pair.name
    groups = {m: plan.tagged("table2", main, m) for m in COMPARED}
    groups["adaptlps, target without gradient"] = plan.tagged("table4", "M6-nograd")
    out = {}
    for method, runs in groups.items():
        per_step = []
        for run in runs:
            recs = _records(runs_dir / run.name / "metrics.jsonl")
            seconds = sum(r.get("train_s", math.nan) for r in recs)
            steps = recs[-1]["step"] if recs else 0  # fine-tuning runs count from 0 too
            if steps and math.isfinite(seconds):
                per_step.append(seconds / steps)
        if per_step:
            out[method] = float(np.median(per_step))
    return out


SLOW_EPOCH = 1.5  # an epoch this many times its run's median time per step ran on a busy machine


def slowed_runs(plan: Plan, runs_dir: Path) -> dict[str, float]:
    """Runs with epochs that ran slow, and the seconds those epochs took beyond their run's pace.

    An epoch's pace is its wall time (training and evaluation) per step; one over ``SLOW_EPOCH``
    times its run's median pace was slowed by other work on the machine (two torch processes on
    few cores slow each other several times over). Only runs of 3 or more epochs are judged.

    Returns:
        run name -> seconds its slow epochs took beyond the median pace.
    """
    out = {}
    for run in plan.runs:
        recs = _records(runs_dir / run.name / "metrics.jsonl")
        steps = np.diff([0] + [r.get("step", 0) for r in recs])
        times = np.array([r.get("time_s", math.nan) for r in recs], float)
        if len(recs) < 3 or (steps <= 0).any() or not np.isfinite(times).all():
            continue
        pace = np.median(times / steps)
        slow = times > SLOW_EPOCH * pace * steps
        if slow.any():
            out[run.name] = float((times[slow] - pace * steps[slow]).sum())
    return out


def _virtual_rates(plan: Plan, timings: dict, stores: list) -> list[str]:
    lines = []
    for pair, _ in plan.preprocessing():
        t = timings.get(f"preprocess/{pair.name}")
        scans = sum(
            s.n_scans
            for s in stores
            if s.role == "virtual"
            and s.attrs.get("source_dataset") == pair.source
            and s.attrs.get("target_dataset") == pair.target
        )  # with and without pose correction: both were ray cast
        if not t:
            continue
        if not any(v for k, v in t["computed"].items() if k.startswith("raycast")):
            lines.append(f"| {pair.name} | {scans} | cached | |")
            continue
        stage = ", ".join(f"{k} {v:.1f} s" for k, v in t.get("stage_seconds", {}).items())
        # The scan counts come from the stores: without them here (a clone that has the
        # results but not the shards) the rate is not known.
        count, rate = (scans, f"{scans / t['seconds']:.1f}") if scans else ("n/a", "n/a")
        lines.append(f"| {pair.name} | {count} | {t['seconds']:.1f} s | {rate} | {stage} |")
    if not lines:
        return []
    return [
        "| pair | virtual scans (all variants) | wall time | scans/s "
        "| stage spans (wall, first task to last; stages overlap) |",
        "|---|---:|---:|---:|---|",
        *lines,
    ]


def _load_note(plan: Plan, runs_dir: Path) -> str:
    slowed = slowed_runs(plan, runs_dir)
    if not slowed:
        return (
            f"; no run's epoch took over {SLOW_EPOCH}x its run's median time per step (no sign "
            "of other work on the machine)"
        )
    names = ", ".join(f"`{n}`" for n in slowed)
    return (
        f"; epochs over {SLOW_EPOCH}x their run's median time per step (the machine busy with "
        f"other work) add about {sum(slowed.values()) / 60:.1f} min of it, in {names}"
    )


def _adaptlps_words(cfg) -> str:
    # How Table II's AdaptLPS rows were evaluated: after PDC-Lite as the paper does, or in the
    # source batch-norm regime (target_bn = "source"), which PDC-Lite would leave.
    if cfg.adapt_calibrates:
        return "AdaptLPS with all its components, after PDC-Lite as the paper does."
    return (
        "AdaptLPS with IMN and MS-FSOT (IAS), its target batches normalised with the source "
        'batch-norm statistics in training (`target_bn = "source"`) and so evaluated without '
        "PDC-Lite, which would replace them; *AdaptLPS + PDC-Lite* is the same model after it."
    )


def calibration_evaluations(plan: Plan, runs_dir: Path) -> dict[str, tuple[dict, str]]:
    """The main pair's first-seed AdaptLPS run's own target evaluations, by calibration.

    Its ``target`` (calibrated as the run did, PDC-Lite) and ``target-no-calibration``
    evaluations are the timing table's "pdc-lite" and "none" rows: the same checkpoint, scans
    and settings as a separate evaluation would be, so the runner runs only PDC besides them.

    Returns:
        calibration -> (its metrics JSON, its timings key), for the evaluations written so far
        (the calibration is the one the JSON says it ran with).
    """
    cfg = plan.config
    name = f"{cfg.main_pair.name}/adaptlps/s{cfg.seeds[0]}"
    try:
        run = plan.run(name)
    except KeyError:
        return {}
    out: dict[str, tuple[dict, str]] = {}
    for ev in run.evals:
        if ev.role != "target" or ev.dataset != cfg.main_pair.target:
            continue
        m = _read_json(runs_dir / name / f"eval-{ev.name}.json")
        if m is not None:
            out.setdefault(m.get("calibration", ev.calibration), (m, f"eval/{name}/{ev.name}"))
    return out


def _calibration_times(plan: Plan, runs_dir: Path, timings: dict) -> list[str]:
    own = calibration_evaluations(plan, runs_dir)
    found = {}
    for c in ("none", "pdc-lite", "pdc"):
        if c in own:
            m, key = own[c]
        else:
            key = f"extra/calibration-{c}"
            m = _read_json(runs_dir / "extra" / f"calibration-{c}.json")
        t = timings.get(key, {}).get("seconds")
        if m is not None and t is not None:
            found[c] = (m, t)
    base = found.get("none", (None, None))[1]
    rows = []
    for c, (m, t) in found.items():
        extra = "" if c == "none" or base is None else f"{t - base:.1f} s"
        rows.append(f"| {c} | {100 * m['metrics']['PQ']:.1f} | {t:.1f} s | {extra} |")
    if not rows:
        return []
    return [
        "| calibration | PQ | evaluation wall time | recalibration (difference) |",
        "|---|---:|---:|---:|",
        *rows,
    ]


def _learning(plan: Plan, runs_dir: Path) -> list[str]:
    # What each run learned (its result.json's ``learning``, train/diagnostics.py): how far the
    # weights moved and, for the adapting runs, their own terms' start and end on the training
    # curve with the verdict. A run whose adaptation terms stayed flat says so here.
    rows = []
    for run in plan.runs:
        result = _read_json(runs_dir / run.name / "result.json") or {}
        learning = result.get("learning") or {}
        if not learning:
            continue
        weights = learning.get("weights", {}).get("relative")
        losses = learning.get("losses", {})
        task_txt = ", ".join(
            f"{k} {losses[k]['first']:.3f} -> {losses[k]['last']:.3f}"
            for k in ("ce", "lovasz", "center", "offset")
            if k in losses
        )
        a = learning.get("adaptation")
        terms, verdict = "", ""
        if a is not None:
            parts = [
                f"{k} {a[k]['first']:.3f} -> {a[k]['last']:.3f}"
                for k in ("ot", "imn", "gca", "ot_mass")
                if k in a
            ]
            if "domain_acc" in a:
                d = a["domain_acc"]
                parts.append(
                    f"domain accuracy {d['first']:.2f} -> {d['last']:.2f} "
                    f"(best epoch {d['best']:.2f})"
                )
            terms = "; ".join(parts)
            verdict = "learned" if a.get("learned") else (
                f"**not learned** (flat: {', '.join(a.get('flat_terms', [])) or 'domain accuracy'})"
            )  # fmt: skip
        moved = f"{100 * weights:.1f}%" if weights is not None else "n/a"
        rows.append(f"| `{run.name}` | {moved} | {task_txt} | {terms} | {verdict} |")
    if not rows:
        return []
    return [
        "",
        "## Did the runs learn",
        "",
        "Per run: the relative weight change from where it started (||w1 - w0|| / ||w0||), the "
        "task loss terms and the adaptation terms from the start to the end of its training "
        "curve (means of its first and last fifth; the curve's points are a tenth of an epoch), "
        "and the verdict of `train/diagnostics.py`: an adaptation counts as learned when its "
        "terms fell by 5% or more and, for UDABP, its domain classifier was above chance.",
        "",
        "| run | weights moved | task terms | adaptation terms | adaptation |",
        "|---|---:|---|---|---|",
        *rows,
    ]


def _verdict(plan: Plan, lookup) -> list[str]:
    gaps = tables.gap_summary(plan, lookup)
    wins, losses, open_ = [], [], []
    for pair, g in gaps.items():
        ours = g["adaptlps"]
        best_name, best = max(
            ((m, g[m]) for m in BASELINES), key=lambda x: -1e9 if math.isnan(x[1]) else x[1]
        )
        if math.isnan(ours) or math.isnan(best):
            open_.append(pair)
            continue
        text = f"{pair} ({100 * ours:.0f}% against {best_name.upper()}'s {100 * best:.0f}%)"
        (wins if ours > best else losses).append(text)
    lines = []
    if wins:
        lines.append(
            "AdaptLPS closes more of the gap than GCA and UDABP on: " + "; ".join(wins) + "."
        )
    if losses:
        lines.append("**It does not** on: " + "; ".join(losses) + ".")
    if open_:
        lines.append(
            "Not decided (a gap closed is n/a: runs missing, or no gap): " + ", ".join(open_) + "."
        )
    lines += _gap_parts_lines(plan, lookup)
    return lines


def _unlabelled_classes(plan: Plan) -> dict[str, list[str]]:
    # Pair -> the classes of its label space its source dataset's format has no label for.
    from adaptlps.preprocess.fidelity import expressible_classes
    from adaptlps.shared.config import read_toml
    from adaptlps.shared.labels import label_space

    datasets = read_toml(plan.config.config_path).get("datasets", {})
    out = {}
    for pair in plan.config.pairs:
        entry = datasets.get(pair.source, {})
        if "format" not in entry or pair.name not in plan.config.sensor_matched:
            continue
        space = entry.get("label_space", "challenge16")
        can = expressible_classes(entry["format"], space)
        names = label_space(space).names
        absent = [names[i] for i in range(1, len(can)) if not can[i]]
        if absent:
            out[pair.name] = absent
    return out


def _gap_parts_lines(plan: Plan, lookup) -> list[str]:
    # How much of each pair's gap is the sensor's, from its sensor-matched control.
    out = []
    for pair, p in tables.gap_parts(plan, lookup).items():
        if any(math.isnan(p[k]) for k in ("no adaptation", "sensor-matched", "oracle")):
            continue
        ours = tables.gap_closed(p["adaptlps"], p["no adaptation"], p["sensor-matched"])
        ours_text = "n/a" if math.isnan(ours) else f"{100 * ours:.0f}%"
        share = p["sensor share"]
        share_text = "n/a" if math.isnan(share) else f"{100 * share:.0f}%"
        out.append(
            f"- **{pair}:** the source's scenes recorded by the target's sensor reach PQ "
            f"{100 * p['sensor-matched']:.1f} on the target (no adaptation "
            f"{100 * p['no adaptation']:.1f}, oracle {100 * p['oracle']:.1f}): the sensor is "
            f"{share_text} of the gap, the scenes (and the classes the source does not label) "
            "the rest. AdaptLPS "
            f"({100 * p['adaptlps']:.1f}) closes {ours_text} of the sensor's part."
        )
    if out:
        head = (
            "What a sensor adaptation can close (Table II's sensor-matched controls: the model "
            "of a perfect virtual scan):"
        )
        out = ["", head, "", *out]
    return out


def step_keys(plan: Plan, timings: dict) -> set[str]:
    """The keys of ``timings.json`` that time a step of this plan.

    A step the plan no longer has (a run or a sensor-matched control taken out of
    pipelines.toml) keeps its entry in the file, but is no part of what the benchmark costs.
    """
    cfg = plan.config
    keys = {"data"} | {f"preprocess/{p.name}" for p in cfg.pairs}
    keys |= {f"preprocess/{d}" for d in cfg.sensor_matched.values()}
    for run in plan.runs:
        keys |= {f"train/{run.name}"} | {f"eval/{run.name}/{e.name}" for e in run.evals}
    return keys | {k for k in timings if k.startswith("extra/")}


def _result_stamps(runs_dir: Path, names) -> dict[str, str] | None:
    # Each run's result.json digest (it names the commit and the best epoch), None if one is
    # missing: what a drawn figure is tied to.
    stamps = {}
    for name in names:
        path = runs_dir / name / "result.json"
        if not path.exists():
            return None
        stamps[name] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return stamps


def _figures(plan: Plan, runs_dir: Path, shards_dir: Path, fig_dir: Path, lookup) -> list[str]:
    from adaptlps.bench.qualitative import predict_scan, target_scan

    out = []
    seed = plan.config.seeds[0]
    # Qualitative panels as the paper's Fig. 3, one per pair: the middle scan of the validation
    # sequence (a fixed choice, not the most flattering one).
    drawn_path = runs_dir / "extra" / "figures.json"
    drawn = _read_json(drawn_path) or {}
    for pair in plan.config.pairs:
        names = {m: f"{pair.name}/{m}/s{seed}" for m in COMPARED}
        path = fig_dir / f"qualitative-{pair.name}.png"
        stamps = _result_stamps(runs_dir, names.values())
        if not all((runs_dir / n / "best.pt").exists() for n in names.values()):
            # The checkpoints stayed on the machine that trained them (they are not tracked):
            # the panel drawn there stands while its runs' results are the same.
            if stamps is not None and drawn.get(path.name) == stamps and path.exists():
                out.append(f"![qualitative {pair.name}]({path.parent.name}/{path.name})")
            continue
        pq = {m: tables.value(lookup(n, "target"), "PQ") for m, n in names.items()}
        best = max(BASELINES, key=lambda m: -1.0 if math.isnan(pq[m]) else pq[m])
        ckpt = runs_dir / names["adaptlps"] / "best.pt"
        scan = target_scan(ckpt, shards_dir)  # the middle scan
        index = scan["index"]
        preds = {
            "No adaptation": predict_scan(
                runs_dir / names["source-only"] / "best.pt", shards_dir, index
            ),
            best.upper(): predict_scan(runs_dir / names[best] / "best.pt", shards_dir, index),
            "AdaptLPS": predict_scan(ckpt, shards_dir, index),
        }
        path = figures.qualitative_panels(
            path,
            scan["range_m"],
            scan["mask"],
            scan["semantic"],
            preds,
            baseline=best.upper(),
            ours="AdaptLPS",
            title=f"{pair.source} -> {pair.target}, target validation scan {index}; "
            f"{best.upper()} is the best baseline on this pair",
        )
        out.append(f"![qualitative {pair.name}]({path.parent.name}/{path.name})")
        drawn[path.name] = stamps
        write_json(drawn_path, drawn)
    main = plan.config.main_pair.name
    methods = {m: tables.METHOD_NAMES[m] for m in COMPARED}
    results = {}
    for m, label in methods.items():
        metrics = lookup(f"{main}/{m}/s{seed}", "target")
        if metrics is not None:
            results[label] = metrics
    oracle = plan.tagged("oracle", plan.config.main_pair.target)
    if oracle and lookup(oracle[0].name, "target") is not None:
        results[tables.METHOD_NAMES["oracle"]] = lookup(oracle[0].name, "target")
    if results:
        path = figures.per_class_bars(
            fig_dir / "per-class-pq.png",
            results,
            "PQ",
            CHALLENGE16,
            title=f"PQ per class, {main} (seed {seed})",
        )
        out.append(f"![PQ per class]({path.parent.name}/{path.name})")
    runs = {label: runs_dir / f"{main}/{m}/s{seed}/metrics.jsonl" for m, label in methods.items()}
    path = figures.training_curves(
        fig_dir / "training-curves.png",
        runs,
        title=f"Training, {main} (seed {seed}); adapting runs start from the source-only model",
    )
    out.append(f"![training curves]({path.parent.name}/{path.name})")
    gaps = tables.gap_summary(plan, lookup)
    values = {f"{p} {m.upper()}": v for p, g in gaps.items() for m, v in g.items()}
    if values:
        path = figures.bar_chart(
            fig_dir / "gap-closed.png",
            {k: 100 * v for k, v in values.items()},
            "gap closed (%)",
            title="Share of the no-adaptation -> oracle PQ gap closed",
        )
        out.append(f"![gap closed]({path.parent.name}/{path.name})")
    return out


def write_report(
    plan: Plan, shards_dir: str | Path, with_figures: bool = True, command: str = "run"
) -> Path:
    """Write the report (and its figures beside it) from what the run left under runs_dir.

    ``command`` names the ``adaptlps-benchmark`` command that writes it (``run``, or ``report``
    for a rewrite from what a possibly partial run left), as the report's header says.

    Returns:
        The report's path.
    """
    cfg = plan.config
    runs_dir, shards_dir = cfg.runs_dir, Path(shards_dir)
    lookup = tables.file_lookup(runs_dir)
    timings = _read_json(runs_dir / "timings.json") or {}
    report = cfg.report
    fig_dir = report.parent / (report.stem + "-figures")
    fig_dir.mkdir(parents=True, exist_ok=True)
    # The steps' own wall times, summed: what the benchmark costs, however often it was resumed
    # (a step done by an earlier session keeps that session's time).
    steps = step_keys(plan, timings)
    total = sum(v.get("seconds", 0) for k, v in timings.items() if k in steps)
    sessions = int(timings.get("benchmark", {}).get("sessions", 1))
    resumed = f"; run in {sessions} sessions (resumed)" if sessions > 1 else ""
    train = dict(cfg.train)
    missing = [r.name for r in plan.runs if not (runs_dir / r.name / "result.json").exists()]
    quick = " --quick" if cfg.quick else ""
    how = (
        f"`adaptlps-benchmark run{quick}` (`make benchmark{'-quick' if cfg.quick else ''}`)"
        if command == "run"
        else f"`adaptlps-benchmark {command}{quick}` from what the runs left"
    )
    L = [
        f"# AdaptLPS benchmark on synthetic domain pairs{' (quick)' if cfg.quick else ''}",
        "",
        f"Written {dt.datetime.now(dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} by {how}. Every "
        f"number below was read from the files the runs wrote under `{runs_dir.name}/`.",
        "",
        f"- **Machine:** {_machine()}.",
        f"- **Run time:** {total / 60:.1f} min, the sum of its steps (data, preprocessing, "
        f"{len(plan.runs) - len(missing)} of {len(plan.runs)} training runs and their "
        f"evaluations, measurements){resumed}{_load_note(plan, runs_dir)}.",
        f"- **Seeds:** {list(cfg.seeds)} on {cfg.main_pair.name}; seed {cfg.seeds[0]} elsewhere.",
        f"- **Scale:** {cfg.source_steps} steps for models trained from scratch, "
        f"{cfg.adapt_steps} steps of fine-tuning for the adapting methods (from the source-only "
        f"model of the same seed), an evaluation every {cfg.steps_per_epoch} steps with model "
        f"selection on source-validation PQ (no target labels). Training: "
        + ", ".join(f"{k} = {v}" for k, v in train.items())
        + "; the default 0.25 M-parameter network.",
        "- **Data:** the synthetic worlds of `make demo-data` (suburban hdl64 `kitti`, urban hdl32 "
        "`nuscenes`, urban Pandar64 `pandaset`); labelled target scans are used for evaluation "
        "and for the oracle only.",
    ]
    from adaptlps.shared.store import find_shards, git_sha

    stores = find_shards(shards_dir) if shards_dir.is_dir() else []  # opened once, used thrice
    commits = _store_commits(stores)
    trained = _run_commits(runs_dir, plan)
    L.append(
        f"- **Code:** this report was written at commit {(git_sha() or 'unknown')[:10]}"
        + (f"; the shard stores were written at {', '.join(commits)}" if commits else "")
        + (f"; the runs were trained at {', '.join(trained)}" if trained else "")
        + ". A later commit may give other numbers: `make benchmark` recomputes the stages whose"
        " inputs changed, and skips finished runs (remove the runs folder to train them again)."
    )
    sizes = _store_sizes(stores, plan)
    if sizes:
        L += [
            "",
            "<details><summary>Shard stores</summary>",
            "",
            *(f"- {s}" for s in sizes),
            "",
            "</details>",
        ]
    L += ["", "## Verdict", "", *_verdict(plan, lookup)]
    if missing:
        L += [
            "",
            f"**Incomplete:** {len(missing)} of {len(plan.runs)} runs have not finished (their "
            "numbers read n/a); rerunning the same command resumes the benchmark where it stopped.",
        ]
    failed = _read_json(runs_dir / "failed.json") or {}
    if failed:
        L += ["", f"**{len(failed)} run(s) failed**; their numbers read n/a:", ""]
        L += [f"- `{name}`: {why.splitlines()[0]}" for name, why in failed.items()]
    L += [
        "",
        "## Table I: PQ without adaptation, in-domain and cross-domain",
        "",
        "Each source trained on its own scans at its own resolution, tested on its own validation "
        "scans and on each target's. The in-domain value is read on the validation scans that "
        "also selected the model's epoch (model selection on source-validation PQ), as the "
        "paper reports on its validation splits: it is the best epoch's, so slightly optimistic.",
        "",
        tables.table1(plan, lookup),
        "",
        "## Table II: domain adaptation, per pair",
        "",
        "Values in %; mean ± std over the seeds where there are several. Gap closed = (method - "
        "no adaptation) / (oracle - no adaptation) in PQ. GCA and UDABP run as published (no IMN, "
        "no PDC-Lite); " + _adaptlps_words(cfg),
    ]
    if cfg.sensor_matched:
        L[-1] += (
            f" *{tables.MATCHED_LABEL}* is the source's worlds (the same scenes, the same "
            "trajectories) recorded by the target's sensor, written as the source is (so with "
            "the source's classes; `scripts/demo-data.sh --sensor-matched`), trained as the "
            "oracle is (first seed) and tested on the target, on the pairs that "
            "`[benchmark] sensor_matched` names: the model of a perfect virtual "
            "scan, so the most a sensor adaptation can reach. The oracle's lead over it is the "
            "scenes' gap (the worlds' styles and layouts, and the classes the source does not "
            "label), which no model of the sensor removes. Sensor gap closed = (method - no "
            "adaptation) / (that row - no adaptation)."
        )
    for pair in cfg.pairs:
        L += ["", f"### {pair.source} -> {pair.target}", "", tables.table2(plan, lookup, pair.name)]
    apart = tables.gap_apart(plan, lookup)
    if apart:
        L += [
            "",
            "### The gap taken apart",
            "",
            "First seed, PQ in %. *Source scenes*: the sensor-matched control's validation "
            "scans, the source's own validation worlds as the target's sensor records them, so "
            "no scene gap is left: what is lost there is the sensor's alone, and *AdaptLPS "
            "closes* is its share of (sensor-matched - no adaptation) there. AdaptLPS as trained "
            "(no PDC-Lite) in both; the sensor-matched control is read on the scans that "
            "selected its epoch (slightly optimistic). *Target*: the same models on the "
            "target's validation scans; the sensor's share = (sensor-matched - no adaptation) / "
            "(oracle - no adaptation), the rest being the scenes'.",
            "",
            apart,
        ]
        missing = _unlabelled_classes(plan)
        if missing:
            L += [
                "",
                "The scenes' part includes the classes a source's labels do not have: no model "
                "trained on the source (the control included) can find them on the target. "
                + "; ".join(f"{pair}: {', '.join(names)}" for pair, names in missing.items())
                + ".",
            ]
    if cfg.semantic_pair is not None:
        L += [
            "",
            f"## Table III: semantic segmentation, 13 classes ({cfg.semantic_pair.source} -> "
            f"{cfg.semantic_pair.target})",
            "",
            "Semantic-only variants (no instance head); AdaptLPS samples by class. IoU in %.",
            "",
            tables.table3(plan, lookup),
        ]
    if cfg.ablation:
        L += [
            "",
            f"## Table IV: ablation on {cfg.main_pair.source} -> {cfg.main_pair.target}",
            "",
            "PC pose correction, IMN intensity mapping, PDC-Lite first-BN recalibration, MS-FSOT "
            "multi-scale unbalanced OT (random sampling), IAS instance-aware sampling. M1 trains "
            "on "
            "virtual scans rendered without pose correction (and is tested on uncorrected target "
            "stores). IMN in M3-M6 is ours: trained end to end and also regressing the monotone "
            "map of the target intensities onto the source's (its affine part fitted like "
            "batch-norm statistics). The last row is M6 with the paper's IMN, trained end to end "
            "only (`imn_weight = 0`); its M3 would be M2 itself, since without an adaptation "
            "loss no gradient reaches IMN. The row after it is M6 with the target forward run "
            "without gradient (`target_backward = false`, the cheaper step of the timings): the "
            "adaptation losses then move the network through the source features only."
            + (
                ""
                if cfg.adapt_calibrates
                else " M5 and M6 train in the source batch-norm regime "
                '(`target_bn = "source"`) and are evaluated without PDC-Lite: MS-FSOT\'s share '
                "is M5 - M3, and M4 is M3 after PDC-Lite."
            ),
            "",
            tables.table4(plan, lookup),
        ]
    L += _learning(plan, runs_dir)
    fidelity = _read_json(runs_dir / "extra" / "fidelity.json")
    if fidelity:
        from adaptlps.preprocess.fidelity import format_fov_line, format_table

        L += [
            "",
            "## Pipeline fidelity",
            "",
            f"Virtual scans of {cfg.main_pair.name} against the synthetic world's ideal "
            f"{fidelity['gt_sensor']} scans ({fidelity['virtual']['scans']} scans), and naive "
            "re-projection of the single source scan:",
            "",
            "```",
            format_table({"virtual": fidelity["virtual"], "naive": fidelity["naive"]}),
            "```",
        ]
        if "hit_iou_in_source_fov" in fidelity:
            L += ["", format_fov_line(fidelity) + "."]
        if "virtual_common" in fidelity:
            L += [
                "",
                "On the pixels both return (naive re-projection returns only where source points "
                "fall, the easier pixels):",
                "",
                "```",
                format_table(
                    {"virtual": fidelity["virtual_common"], "naive": fidelity["naive_common"]}
                ),
                "```",
            ]
    L += ["", "## Timings", ""]
    rates = _virtual_rates(plan, timings, stores)
    if rates:
        L += ["Preprocessing, as measured by the session that computed it:", "", *rates, ""]
    cal = _calibration_times(plan, runs_dir, timings)
    if cal:
        L += [f"PDC against PDC-Lite on {cfg.main_pair.name}'s AdaptLPS model:", "", *cal, ""]
    steps = _step_times(plan, runs_dir)
    if steps:
        so = steps.get("source-only")
        L += [
            "Training step (steps alone, evaluation excluded), main pair, median over the seeds. "
            "These are the training runs' own clocks, each under whatever load its machine had "
            "while it ran (a run beside other work takes up to 3x longer), so methods trained "
            "at different times compare loosely; the paired measurement below is the like for "
            "like one:",
            "",
        ]
        L += ["| method | s/step | x source-only |", "|---|---:|---:|"]
        for m, v in steps.items():
            L.append(f"| {m} | {v:.2f} | {v / so:.2f} |" if so else f"| {m} | {v:.2f} | |")
        L.append("")
    step_log = runs_dir / "extra" / "adapt_step.txt"
    if step_log.exists():
        L += [
            "The same steps measured apart (`benchmarks/bench_adapt_step.py`): each method's "
            "step on batches read beforehand, the methods stepping in turn so that they share "
            "whatever load the machine had, from the main pair's source-only model; medians in "
            "seconds, with the parts of the adaptation loss:",
            "",
            "```",
            step_log.read_text().strip(),
            "```",
            "",
        ]
    ot_log = runs_dir / "extra" / "bench_ot.txt"
    if ot_log.exists():
        L += [
            "Our unbalanced Sinkhorn against POT (`benchmarks/bench_ot.py`):",
            "",
            "```",
            ot_log.read_text().strip(),
            "```",
            "",
        ]
    L += _pdc_lite_section(plan, lookup, shards_dir)
    if with_figures:
        L += [
            "## Figures",
            "",
            *(f"{f}\n" for f in _figures(plan, runs_dir, shards_dir, fig_dir, lookup)),
        ]
    n = len(cfg.seeds)
    seeds = f"{n} seeds on the main pair, one elsewhere" if n > 1 else "One seed"
    L += ["## Where this differs from the paper, and why", ""]
    L += [d.format(seeds=seeds, steps=cfg.source_steps, adapt=cfg.adapt_steps) for d in DIFFERENCES]
    if not cfg.adapt_calibrates:
        L.append(SOURCE_REGIME)
    tmp = report.with_suffix(".tmp")
    tmp.write_text("\n".join(L) + "\n")
    os.replace(tmp, report)
    return report


SOURCE_REGIME = (
    "- **Batch norm.** The paper's AdaptLPS recalibrates the first batch norm on target scans "
    "before evaluating (PDC-Lite). Here the adapting runs normalise target batches with the "
    'source\'s running statistics in training (`target_bn = "source"`) and are evaluated the '
    "same way, without PDC-Lite, the regime that scored best on the demo pair (README: Batch "
    "norm); Table II's *AdaptLPS + PDC-Lite* rows measure PDC-Lite on these models."
)

DIFFERENCES = [
    "- **Data.** Synthetic worlds of a few hundred scans replace SemanticKITTI (23k scans), "
    "nuScenes (34k) and PandaSet (6k). The domain gaps are the simulated ones: sensor geometry "
    "(beams, field of view, mounting height), intensity calibration and scene style (suburban "
    "against urban). Absolute PQ values are therefore not comparable with the paper's.",
    "- **Scale.** A 0.25 M-parameter range-image network trained for {steps} steps from "
    "scratch ({adapt} to fine-tune) on 2 CPU cores, where the paper trains EfficientLPS (and "
    "BonnetalPS) for 200 epochs at batch 12 on GPUs. Thing classes (small, few instances per "
    "scan) suffer most from the short schedule: compare PQ<sup>Th</sup> with PQ<sup>St</sup> in "
    "Table II.",
    "- **Protocol.** Adapting methods fine-tune the source-only model for a fixed number of steps "
    "with Adam (the paper's BonnetalPS setting); SGD at 0.07 diverged when fine-tuning at this "
    "scale. Model selection uses source-validation PQ, never target labels.",
    "- **Seeds.** {seeds}: differences within a standard deviation (or, with one seed, "
    "of a few points) are not evidence either way.",
    "- **IMN.** Besides the end-to-end gradient, IMN regresses the monotone 1-D transport map of "
    "the target intensities onto the source's (its affine part fitted like batch-norm "
    "statistics), since nuScenes-style intensities sit about 3 standard deviations below "
    "KITTI-style ones; the paper's IMN is trained end to end only, and Table IV's last row "
    "measures it.",
    "- **Post-processing.** Every evaluation refines the semantic labels with RangeNet++'s "
    "kNN post-processing (the 5 pixels nearest in range in a 5 x 5 window, 1 m cutoff; "
    "`knn = 0` turns it off) before the Panoptic-DeepLab grouping.",
]
