"""PNG figures of the benchmark report: qualitative range-image panels, per-class bars, curves.

Every function draws one figure on matplotlib's Agg canvas (a ``Figure`` bound to
``FigureCanvasAgg`` directly, never pyplot, so no GUI backend is touched, no global backend is
switched and no figure outlives its call), writes it to a temporary file next to the target and
renames it into place, so a report never links a half-written PNG. Sizes are fixed in inches
and saved without ``bbox_inches="tight"``: the pixel size of a figure is its size times the dpi.

Colours of classes are those of the preprocessing previews (``adaptlps.preprocess.preview``),
so a class looks the same in every picture of the project.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from adaptlps.preprocess.preview import CLASS_COLOURS, colour_semantic
from adaptlps.shared.errors import DataError
from adaptlps.shared.labels import CHALLENGE16, LabelSpace

DPI = 120

# Improvement/error map colours (RGB). Not evaluated (invalid or unlabelled pixels) is black.
# The paper's Fig. 3 scheme: green improved, blue worse, red wrong in both.
IMPROVED = (40, 190, 60)  # ours right, baseline wrong
WORSE = (40, 90, 235)  # ours wrong, baseline right
BOTH_RIGHT = (205, 205, 205)
BOTH_WRONG = (225, 35, 35)
NOT_EVALUATED = (0, 0, 0)

# Train-log keys of adaptation losses (train/adapt.py), drawn when a run logged them.
ADAPT_KEYS = ("ot", "gca", "udabp", "entropy")

# Layout of the qualitative figure, in inches: a 32 x 1024 image is drawn 12 x 1.1 (rows
# stretched, aspect="auto"), with room on the right for the colour bar and the legends.
_PANEL_W, _PANEL_H, _ROW_GAP = 12.0, 1.1, 0.32
_LEFT, _RIGHT, _TOP, _TOP_TITLE, _BOTTOM = 0.15, 2.45, 0.3, 0.55, 0.12


# --- pure helpers ---------------------------------------------------------------------------------


def improvement_map(
    ground_truth: np.ndarray,
    mask: np.ndarray,
    baseline_pred: np.ndarray,
    ours_pred: np.ndarray,
    ignore_index: int = 0,
) -> np.ndarray:
    """Colour every pixel by which of two predictions is right.

    Args:
        ground_truth: (H, W) int, true classes.
        mask: (H, W) bool, True where the pixel holds a return.
        baseline_pred: (H, W) int, the baseline's classes.
        ours_pred: (H, W) int, our classes.
        ignore_index: the unlabelled class, never evaluated.

    Returns:
        (H, W, 3) uint8: ``IMPROVED`` (green) where ours is right and the baseline wrong,
        ``WORSE`` (blue) where ours is wrong and the baseline right, ``BOTH_RIGHT`` (light grey),
        ``BOTH_WRONG`` (red), black where the pixel is invalid or unlabelled.
    """
    gt, mask, base, ours = _check_shapes(ground_truth, mask, baseline_pred, ours_pred)
    evaluated = mask & (gt != ignore_index)
    # Two bits per pixel (ours right, baseline right) index a four-colour palette.
    code = 2 * (ours == gt).astype(np.intp) + (base == gt).astype(np.intp)
    palette = np.array([BOTH_WRONG, WORSE, IMPROVED, BOTH_RIGHT], np.uint8)
    rgb = palette[code]
    rgb[~evaluated] = NOT_EVALUATED
    return rgb


def pixel_accuracy(
    prediction: np.ndarray, ground_truth: np.ndarray, mask: np.ndarray, ignore_index: int = 0
) -> float:
    """Fraction of valid, labelled pixels whose predicted class is right (NaN if there are none).

    Args:
        prediction: (H, W) int, predicted classes.
        ground_truth: (H, W) int, true classes.
        mask: (H, W) bool, valid pixels.
        ignore_index: the unlabelled class, never evaluated.
    """
    pred, gt, mask = _check_shapes(prediction, ground_truth, mask)
    evaluated = mask & (gt != ignore_index)
    n = int(evaluated.sum())
    return float((pred[evaluated] == gt[evaluated]).sum() / n) if n else float("nan")


def _check_shapes(*arrays) -> list[np.ndarray]:
    arrays = [np.asarray(a) for a in arrays]
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or arrays[0].ndim != 2:
        raise ValueError(f"expected (H, W) arrays of one shape, got {[a.shape for a in arrays]}")
    return arrays


def _finite(value) -> float:
    """A metric as a float; NaN for None (how the trainer writes NaN to JSON) or non-numbers."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):  # numpy scalars too
        return float("nan")
    value = float(value)
    return value if math.isfinite(value) else float("nan")


# --- matplotlib plumbing --------------------------------------------------------------------------


def _figure(width_in: float, height_in: float):
    """A Figure on an Agg canvas (lazy import: the module is cheap to import without drawing)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path | str) -> Path:
    """Write the figure as PNG atomically: a temporary file in the same folder, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=DPI)
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a report's figure is for everyone
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _method_colours(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


# --- 1. qualitative panels ------------------------------------------------------------------------


def qualitative_panels(
    path: Path | str,
    range_m: np.ndarray,
    mask: np.ndarray,
    ground_truth: np.ndarray,
    predictions: Mapping[str, np.ndarray],
    baseline: str,
    ours: str,
    title: str = "",
    space: LabelSpace = CHALLENGE16,
) -> Path:
    """Write the paper's Fig. 3 for one scan: input, ground truth, predictions, improvement map.

    Rows, top to bottom: (a) the range image coloured by range (viridis, invalid black), (b) the
    ground-truth classes, then one row per prediction in the order given (each titled with its
    pixel accuracy on valid, labelled pixels), and last the improvement/error map of ``ours``
    against ``baseline`` (see ``improvement_map``). Semantic rows are black where the pixel is
    invalid; the class legend lists the classes shown.

    Args:
        path: the PNG to write.
        range_m: (H, W) float, metres.
        mask: (H, W) bool, True where the pixel holds a return.
        ground_truth: (H, W) int, true classes of ``space``.
        predictions: ordered name -> (H, W) int predicted classes.
        baseline: the key of ``predictions`` compared against.
        ours: the key of ``predictions`` whose improvement is shown.
        title: figure title.
        space: the label space (class names, ignore index).

    Returns:
        The written path.

    Raises:
        KeyError: ``baseline`` or ``ours`` is not a key of ``predictions``.
        ValueError: arrays of different shapes.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    for key in (baseline, ours):
        if key not in predictions:
            raise KeyError(f"qualitative_panels: no prediction {key!r}; have {list(predictions)}")
    range_m, mask, gt, *preds = _check_shapes(range_m, mask, ground_truth, *predictions.values())
    mask = mask.astype(bool)
    preds = dict(zip(predictions, preds, strict=True))
    ignore = space.ignore_index

    # Range colours: viridis over [0, farthest return], so near objects still stand apart.
    valid_range = range_m[mask]
    vmax = float(valid_range.max()) if valid_range.size and valid_range.max() > 0 else 1.0
    norm = Normalize(0.0, vmax)
    range_rgb = (colormaps["viridis"](norm(range_m))[..., :3] * 255).astype(np.uint8)
    range_rgb[~mask] = 0

    def semantic_rgb(classes):
        return colour_semantic(np.where(mask, classes, ignore))

    rows = [("input range image", range_rgb), ("ground truth", semantic_rgb(gt))]
    for name, pred in preds.items():
        acc = pixel_accuracy(pred, gt, mask, ignore)
        acc_txt = "n/a" if math.isnan(acc) else f"{100 * acc:.1f} %"
        rows.append((f"{name} (pixel accuracy {acc_txt})", semantic_rgb(pred)))
    evaluated = mask & (gt != ignore)
    ours_ok, base_ok = preds[ours] == gt, preds[baseline] == gt
    n_better = int((evaluated & ours_ok & ~base_ok).sum())
    n_worse = int((evaluated & ~ours_ok & base_ok).sum())
    rows.append(
        (
            f"improvement/error map: {ours} vs {baseline} "
            f"({n_better} pixels improved, {n_worse} worse)",
            improvement_map(gt, mask, preds[baseline], preds[ours], ignore),
        )
    )

    # Axes placed in inches, so that every panel has the same 12 x 1.1 in size.
    top = _TOP_TITLE if title else _TOP
    n = len(rows)
    fig_w = _LEFT + _PANEL_W + _RIGHT
    fig_h = top + n * _PANEL_H + (n - 1) * _ROW_GAP + _BOTTOM
    fig = _figure(fig_w, fig_h)
    if title:
        fig.suptitle(title, fontsize=11, y=1 - 0.12 / fig_h, va="top")
    axes = []
    for i, (row_title, img) in enumerate(rows):
        y_top = fig_h - top - i * (_PANEL_H + _ROW_GAP)
        ax = fig.add_axes(
            (_LEFT / fig_w, (y_top - _PANEL_H) / fig_h, _PANEL_W / fig_w, _PANEL_H / fig_h)
        )
        # aspect="auto" stretches the beams (rows) so a 32-row image is readable at 12 in wide.
        ax.imshow(img, aspect="auto", interpolation="nearest")
        ax.set_title(f"({chr(ord('a') + i)}) {row_title}", fontsize=9, loc="left", pad=3)
        ax.set_xticks([])
        ax.set_yticks([])
        axes.append(ax)

    cax = axes[0].inset_axes((1.008, 0.0, 0.012, 1.0))
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), cax=cax)
    bar.set_label("range (m)", fontsize=8)
    bar.ax.tick_params(labelsize=7)

    # Class legend beside the semantic rows: only classes that appear on a valid pixel. One
    # column fits: the rows below the ground truth leave >= 3 in, 16 classes at 7 pt take ~2.
    shown = np.zeros(space.num_classes, bool)
    for classes in [gt, *preds.values()]:
        c = classes[mask]
        c = c[(c >= 0) & (c < space.num_classes)]
        shown[np.unique(c)] = True
    shown[ignore] = False
    handles = [
        Patch(facecolor=CLASS_COLOURS[c] / 255.0, edgecolor="none", label=space.names[c])
        for c in np.flatnonzero(shown)
    ]
    if handles:
        _side_legend(
            axes[1],
            handles,
            "upper left",
            1.0,
            labelspacing=0.25,
            title="classes",
            title_fontsize=8,
            alignment="left",
        )
    error_handles = [
        Patch(facecolor=np.array(rgb) / 255.0, edgecolor="0.5", linewidth=0.5, label=label)
        for rgb, label in (
            (IMPROVED, f"{ours} right, {baseline} wrong"),
            (WORSE, f"{ours} wrong, {baseline} right"),
            (BOTH_RIGHT, "both right"),
            (BOTH_WRONG, "both wrong"),
            (NOT_EVALUATED, "invalid / unlabelled"),
        )
    ]
    _side_legend(axes[-1], error_handles, "lower left", 0.0, labelspacing=0.2)
    return _save(fig, path)


def _side_legend(ax, handles, loc: str, y: float, **style) -> None:
    """A small frameless legend just right of ``ax``, its ``loc`` corner at height ``y``."""
    ax.legend(
        handles=handles,
        loc=loc,
        bbox_to_anchor=(1.008, y),
        borderaxespad=0.0,
        fontsize=7,
        handlelength=1.2,
        frameon=False,
        **style,
    )


# --- 2. per-class bars ----------------------------------------------------------------------------


def _class_value(entry, metric: str) -> float:
    """One class's metric, NaN when it has no value or the class never occurred.

    ``PanopticEvaluator.compute()`` lists every class, writing 0 for a class with no segment in
    the ground truth nor the predictions (TP = FP = FN = 0); such a 0 is a placeholder, not a
    score, so it is drawn as "no value" like NaN (None in JSON).
    """
    if not isinstance(entry, Mapping):
        return float("nan")
    value = _finite(entry.get(metric))
    counts = [entry.get(k) for k in ("TP", "FP", "FN")]
    if value == 0 and all(isinstance(c, int | float) and c == 0 for c in counts):
        return float("nan")
    return value


def per_class_bars(
    path: Path | str,
    results: Mapping[str, Mapping],
    metric: str = "PQ",
    space: LabelSpace = CHALLENGE16,
    title: str = "",
) -> Path:
    """Write grouped bars of one metric per class (in %), one bar series per method.

    Thing classes come first, then stuff, parted by a dashed line. A class without a value for
    a method (missing, NaN, or absent from both ground truth and predictions) gets no bar but a
    small cross at 0, and stays on the axis.

    Args:
        path: the PNG to write.
        results: ordered method -> metrics dict of ``PanopticEvaluator.compute()`` (read from
            JSON or not): ``metrics["classes"][class_name][metric]`` in [0, 1].
        metric: the per-class key: "PQ", "SQ", "RQ" or "IoU".
        space: the label space whose classes form the x axis (ignore left out).
        title: figure title.

    Returns:
        The written path.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.transforms import blended_transform_factory

    things = [c for c in sorted(space.things) if c != space.ignore_index]
    stuff = [c for c in space.stuff if c != space.ignore_index]
    classes = things + stuff
    names = [space.names[c] for c in classes]
    methods = list(results)
    values = np.full((len(methods), len(classes)), np.nan)
    for m, method in enumerate(methods):
        per_class = (results[method] or {}).get("classes") or {}
        values[m] = [_class_value(per_class.get(name), metric) for name in names]
    overall_key = {"IoU": "mIoU"}.get(metric, metric)

    n_m, n_c = max(len(methods), 1), len(classes)
    fig_w = min(22.0, max(7.0, 3.2 + n_c * (0.16 + 0.1 * n_m)))
    fig = _figure(fig_w, 4.8)
    ax = fig.add_subplot()
    x = np.arange(n_c)
    width = 0.82 / n_m
    colours = _method_colours(n_m)
    # Legend proxies: a method without any bar still gets its colour in the legend.
    handles, labels = [], []
    for m, method in enumerate(methods):
        offset = (m - (n_m - 1) / 2) * width
        ok = np.isfinite(values[m])
        overall = _finite((results[method] or {}).get(overall_key))
        label = method if math.isnan(overall) else f"{method} ({overall_key} {100 * overall:.1f})"
        ax.bar(x[ok] + offset, 100 * values[m, ok], width, color=colours[m])
        handles.append(Patch(facecolor=colours[m], label=label))
        labels.append(label)
        if (~ok).any():
            # Lifted off the axis line and unclipped, so the cross stays whole and visible.
            ax.plot(
                x[~ok] + offset, np.full((~ok).sum(), 1.5), "x", color=colours[m], ms=4, mew=1,
                clip_on=False,
            )  # fmt: skip

    if things and stuff:
        ax.axvline(len(things) - 0.5, color="0.4", ls="--", lw=0.8)
    # Group captions in data x, axes y, so they stay above the bars whatever the values.
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    for start, group, caption in ((0, things, "things"), (len(things), stuff, "stuff")):
        if group:
            ax.text(
                start + (len(group) - 1) / 2, 0.97, caption, transform=trans,
                ha="center", va="top", fontsize=8, color="0.3",
            )  # fmt: skip
    ax.set_xticks(x, names, rotation=40, ha="right", rotation_mode="anchor", fontsize=8)
    ax.set_xlim(-0.6, n_c - 0.4)
    ax.set_ylim(0, 108)
    ax.set_ylabel(f"{metric} (%)")
    ax.set_xlabel("class")
    ax.grid(axis="y", color="0.88", lw=0.6)
    ax.set_axisbelow(True)
    ax.set_title(title or f"per-class {metric}", fontsize=10)
    if np.isnan(values).any():
        handles.append(Line2D([], [], ls="none", marker="x", color="0.3", ms=4))
        labels.append("no value (absent class)")
    if handles:
        ax.legend(
            handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
            frameon=False, borderaxespad=0.0,
        )  # fmt: skip
    fig.tight_layout()
    return _save(fig, path)


# --- 3. training curves ---------------------------------------------------------------------------


def _read_records(path: Path | str) -> list[dict]:
    """The records of a metrics.jsonl; [] for a missing or empty file.

    A malformed last line is dropped (a run killed mid-write); a malformed earlier line raises.
    """
    path = Path(path)
    if not path.is_file():
        return []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    records = []
    for i, line in enumerate(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise DataError(path, f"line {i + 1} is not JSON") from None
        if isinstance(record, dict):
            records.append(record)
    return records


def _series(records: list[dict], *keys: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one nested key over the records, NaN where a record lacks it."""
    steps, values = [], []
    for record in records:
        step = _finite(record.get("step"))
        if math.isnan(step):
            continue
        value = record
        for key in keys:
            value = value.get(key) if isinstance(value, Mapping) else None
        steps.append(step)
        values.append(_finite(value))
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], np.asarray(values, np.float64)[order]


def training_curves(path: Path | str, runs: Mapping[str, Path | str], title: str = "") -> Path:
    """Write the training curves of runs: task loss, validation PQ and adaptation losses by step.

    Subplots sharing the x axis (step): the mean task loss; PQ (%) on the source validation set
    (solid) and the target validation set (dashed, when logged); and, if any run logged one,
    the adaptation losses ("ot", "gca", "udabp", "entropy"). A run whose file is missing, empty
    or without steps is left out and named in the first legend's title.

    Args:
        path: the PNG to write.
        runs: ordered run name -> path of the metrics.jsonl written by the trainer.
        title: figure title.

    Returns:
        The written path.

    Raises:
        DataError: a line other than the last of a metrics.jsonl is not JSON.
    """
    data = {name: _read_records(p) for name, p in runs.items()}
    skipped = [name for name, recs in data.items() if not len(_series(recs, "step")[0])]
    data = {name: recs for name, recs in data.items() if name not in skipped}
    adapt = {
        name: [k for k in ADAPT_KEYS if any(k in (r.get("train") or {}) for r in recs)]
        for name, recs in data.items()
    }
    n_axes = 3 if any(adapt.values()) else 2
    fig = _figure(9.0, 0.6 + 2.6 * n_axes)
    axes = fig.subplots(n_axes, 1, sharex=True, squeeze=True)
    colours = dict(zip(data, _method_colours(len(data)), strict=True))
    line = {"marker": "o", "ms": 3, "lw": 1.3}  # markers: a run with few evaluations stays visible

    for name, recs in data.items():
        steps, task = _series(recs, "train", "task")
        if np.isfinite(task).any():
            axes[0].plot(steps, task, color=colours[name], label=name, **line)
        for split, style in (("source_val", "-"), ("target_val", "--")):
            steps, pq = _series(recs, split, "PQ")
            if np.isfinite(pq).any():
                axes[1].plot(
                    steps, 100 * pq, ls=style, color=colours[name],
                    label=f"{name} {split.split('_')[0]}", **line,
                )  # fmt: skip
        for k, key in enumerate(adapt[name]):
            steps, loss = _series(recs, "train", key)
            axes[2].plot(
                steps, loss, ls=("-", "--", ":", "-.")[k % 4], color=colours[name],
                label=f"{name} {key}", **line,
            )  # fmt: skip

    axes[0].set_ylabel("task loss")
    axes[0].set_title("training task loss (mean per evaluation interval)", fontsize=9)
    axes[1].set_ylabel("PQ (%)")
    axes[1].set_title("validation PQ: source (solid), target (dashed)", fontsize=9)
    if n_axes == 3:
        axes[2].set_ylabel("adaptation loss")
        axes[2].set_title("adaptation losses", fontsize=9)
    axes[-1].set_xlabel("step")
    legend_title = f"not plotted (no records): {', '.join(skipped)}" if skipped else None
    for i, ax in enumerate(axes):
        ax.grid(color="0.9", lw=0.6)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, title=legend_title if i == 0 else None, title_fontsize=7)
        elif i == 0:
            ax.text(
                0.5, 0.5, legend_title or "no records", transform=ax.transAxes,
                ha="center", va="center", fontsize=8, color="0.4",
            )  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# --- 4. plain bars --------------------------------------------------------------------------------


def bar_chart(
    path: Path | str,
    values: Mapping[str, float],
    ylabel: str,
    title: str = "",
    errors: Mapping[str, float] | None = None,
) -> Path:
    """Write one bar per name (e.g. timings, or the share of the domain gap closed).

    Each bar is labelled with its value; a NaN or None value gets "n/a" and no bar.

    Args:
        path: the PNG to write.
        values: ordered name -> value.
        ylabel: the y axis label (with its unit).
        title: figure title.
        errors: optional name -> standard deviation, drawn as error bars.

    Returns:
        The written path.
    """
    names = list(values)
    v = np.array([_finite(values[n]) for n in names], np.float64)
    err = np.array([_finite((errors or {}).get(n)) for n in names], np.float64)
    ok = np.isfinite(v)
    err = np.where(ok & np.isfinite(err), np.abs(err), 0.0)
    fig = _figure(min(16.0, max(5.5, 1.6 + 0.75 * len(names))), 4.2)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    colours = _method_colours(len(names))
    ax.bar(x[ok], v[ok], 0.65, color=[colours[i] for i in np.flatnonzero(ok)])
    if (err > 0).any():
        e = err > 0
        ax.errorbar(x[e], v[e], yerr=err[e], fmt="none", ecolor="0.2", capsize=4, lw=1)
    # Value labels beyond the bar's end (and its error bar): above positives, below negatives.
    for i in range(len(names)):
        if ok[i]:
            up = v[i] >= 0
            ax.annotate(
                f"{v[i]:.3g}", (x[i], v[i] + (err[i] if up else -err[i])),
                xytext=(0, 3 if up else -3), textcoords="offset points", ha="center",
                va="bottom" if up else "top", fontsize=8,
            )  # fmt: skip
        else:
            ax.annotate(
                "n/a", (x[i], 0), xytext=(0, 3), textcoords="offset points", ha="center",
                va="bottom", fontsize=8, color="0.4",
            )  # fmt: skip
    rotate = len(names) > 8 or any(len(n) > 10 for n in names)
    ax.set_xticks(
        x, names, rotation=30 if rotate else 0, ha="right" if rotate else "center",
        rotation_mode="anchor", fontsize=8,
    )  # fmt: skip
    ax.set_xlim(-0.6, max(len(names), 1) - 0.4)
    # Room above and below for the value labels; the axis always includes 0.
    lo = min(0.0, float(np.min(v[ok] - err[ok]))) if ok.any() else 0.0
    hi = max(0.0, float(np.max(v[ok] + err[ok]))) if ok.any() else 1.0
    pad = 0.12 * (hi - lo) or 1.0
    ax.set_ylim(lo - (pad if lo < 0 else 0.0), hi + (pad if hi > 0 or lo == 0 else 0.0))
    ax.axhline(0, color="0.3", lw=0.6)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", color="0.9", lw=0.6)
    ax.set_axisbelow(True)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
