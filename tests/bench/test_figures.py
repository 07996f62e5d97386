"""Tests of the benchmark figures: files written, sizes, and the improvement map's colours."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from adaptlps.bench import figures as F
from adaptlps.shared.errors import DataError
from adaptlps.shared.labels import CHALLENGE16, SEM13
from adaptlps.train.metrics import PanopticEvaluator

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png(path, width_in=None, height_in=None) -> np.ndarray:
    """Check the file is a PNG (of the given size in inches at F.DPI); return its RGB pixels."""
    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    assert path.stat().st_mode & 0o044 == 0o044  # readable by others, unlike mkstemp's
    with Image.open(path) as im:
        w, h = im.size
        rgb = np.asarray(im.convert("RGB"))
    if width_in is not None:
        assert abs(w - width_in * F.DPI) <= 2
    if height_in is not None:
        assert abs(h - height_in * F.DPI) <= 2
    # Nothing but the figure is left in the folder (the temporary file was renamed).
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    return rgb


def _scan(H=32, W=256, seed=0):
    rng = np.random.default_rng(seed)
    range_m = rng.uniform(1.0, 50.0, (H, W))
    mask = np.ones((H, W), bool)
    mask[:, :16] = False  # a block of invalid pixels
    gt = np.repeat((np.arange(W) // 32 % 16 + 1)[None], H, axis=0)
    gt[:2] = 0  # unlabelled rows
    return range_m, mask, gt


# --- improvement map ------------------------------------------------------------------------------


def test_improvement_map_counts_each_case_exactly():
    range_m, mask, gt = _scan()
    H, W = gt.shape
    wrong = gt % 16 + 1  # another class everywhere
    ours, base = gt.copy(), gt.copy()
    # Column bands: 40..59 ours right / baseline wrong, 60..69 the reverse, 70..99 both wrong.
    base[:, 40:60] = wrong[:, 40:60]
    ours[:, 60:70] = wrong[:, 60:70]
    ours[:, 70:100], base[:, 70:100] = wrong[:, 70:100], wrong[:, 70:100]
    # Wrong predictions on invalid and unlabelled pixels must not count.
    ours[:, :16], base[:2] = wrong[:, :16], wrong[:2]

    rgb = F.improvement_map(gt, mask, base, ours)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8

    def count(colour):
        return int(np.all(rgb == np.array(colour, np.uint8), axis=-1).sum())

    labelled_rows = H - 2
    assert count(F.IMPROVED) == 20 * labelled_rows
    assert count(F.WORSE) == 10 * labelled_rows
    assert count(F.BOTH_WRONG) == 30 * labelled_rows
    assert count(F.BOTH_RIGHT) == (W - 16 - 60) * labelled_rows
    assert count(F.NOT_EVALUATED) == 16 * H + 2 * (W - 16)
    assert (
        count(F.IMPROVED)
        + count(F.WORSE)
        + count(F.BOTH_WRONG)
        + count(F.BOTH_RIGHT)
        + count(F.NOT_EVALUATED)
        == H * W
    )


def test_improvement_map_honours_another_ignore_index():
    gt = np.array([[0, 5], [5, 5]])
    mask = np.ones((2, 2), bool)
    ours = np.array([[0, 5], [5, 1]])
    base = np.array([[1, 1], [5, 5]])
    default = F.improvement_map(gt, mask, base, ours)
    assert tuple(default[0, 0]) == F.NOT_EVALUATED  # class 0 is ignored
    other = F.improvement_map(gt, mask, base, ours, ignore_index=5)
    assert tuple(other[0, 0]) == F.IMPROVED  # now class 0 is evaluated, 5 is not
    assert tuple(other[1, 1]) == F.NOT_EVALUATED


def test_pixel_accuracy_counts_valid_labelled_pixels_only():
    gt = np.array([[1, 1, 0, 2]])
    mask = np.array([[True, True, True, False]])
    pred = np.array([[1, 3, 1, 5]])
    assert F.pixel_accuracy(pred, gt, mask) == pytest.approx(0.5)
    assert math.isnan(F.pixel_accuracy(pred, gt, np.zeros_like(mask)))


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="shape"):
        F.improvement_map(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros((2, 3)), np.zeros(6))


# --- qualitative panels ---------------------------------------------------------------------------


def _last_panel(rgb: np.ndarray, n_rows: int, titled: bool) -> np.ndarray:
    """The pixels inside the last row's image axes (placed in inches by the module)."""
    top = F._TOP_TITLE if titled else F._TOP
    y_top = top + (n_rows - 1) * (F._PANEL_H + F._ROW_GAP)
    r0, r1 = round(y_top * F.DPI) + 3, round((y_top + F._PANEL_H) * F.DPI) - 3
    c0, c1 = round(F._LEFT * F.DPI) + 3, round((F._LEFT + F._PANEL_W) * F.DPI) - 3
    return rgb[r0:r1, c0:c1]


def test_qualitative_panels_writes_the_figure_and_its_error_map(tmp_path):
    range_m, mask, gt = _scan()
    wrong = gt % 16 + 1
    base, ours = gt.copy(), gt.copy()
    base[:, 128:192] = wrong[:, 128:192]  # a quarter of the columns improved by ours
    ours[:, 192:224] = wrong[:, 192:224]  # an eighth made worse
    preds = {"source only": base.copy(), "baseline": base, "ours": ours}

    path = F.qualitative_panels(
        tmp_path / "figs" / "qual.png", range_m, mask, gt, preds, "baseline", "ours", title="K->N"
    )
    assert path == tmp_path / "figs" / "qual.png"
    n_rows = 2 + len(preds) + 1
    width = F._LEFT + F._PANEL_W + F._RIGHT
    height = F._TOP_TITLE + n_rows * F._PANEL_H + (n_rows - 1) * F._ROW_GAP + F._BOTTOM
    rgb = _png(path, width, height)

    # The error-map panel shows the improved and worse shares of the image (nearest resampling
    # of whole column bands keeps them within a few percent).
    panel = _last_panel(rgb, n_rows, titled=True)

    def share(colour):
        return np.all(panel == np.array(colour, np.uint8), axis=-1).mean()

    labelled = (32 - 2) / 32
    assert share(F.IMPROVED) == pytest.approx(64 / 256 * labelled, abs=0.02)
    assert share(F.WORSE) == pytest.approx(32 / 256 * labelled, abs=0.02)


def test_qualitative_panels_with_identical_predictions_shows_no_change(tmp_path):
    range_m, mask, gt = _scan(seed=1)
    pred = np.where(np.arange(gt.shape[1]) % 3 == 0, 1, gt)
    path = F.qualitative_panels(tmp_path / "q.png", range_m, mask, gt, {"a": pred}, "a", "a")
    panel = _last_panel(_png(path), 4, titled=False)
    for colour in (F.IMPROVED, F.WORSE):
        assert not np.all(panel == np.array(colour, np.uint8), axis=-1).any()
    assert np.all(panel == np.array(F.BOTH_WRONG, np.uint8), axis=-1).any()


def test_qualitative_panels_needs_both_keys(tmp_path):
    range_m, mask, gt = _scan()
    with pytest.raises(KeyError, match="missing"):
        F.qualitative_panels(tmp_path / "q.png", range_m, mask, gt, {"a": gt}, "missing", "a")
    assert not list(tmp_path.iterdir())


# --- per-class bars -------------------------------------------------------------------------------


def _evaluated(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    gt = rng.integers(1, 6, (2, 400))
    pred = np.where(rng.random(gt.shape) < 0.8, gt, 1)
    ev = PanopticEvaluator(
        CHALLENGE16.num_classes, things=CHALLENGE16.things, names=CHALLENGE16.names
    )
    ev.add(pred, np.zeros_like(pred), gt, np.zeros_like(gt))
    return ev.compute()


def test_class_value_treats_absent_classes_and_nan_as_no_value():
    assert F._class_value({"PQ": 0.4, "TP": 1, "FP": 0, "FN": 0}, "PQ") == 0.4
    assert F._class_value({"PQ": 0.0, "TP": 0, "FP": 0, "FN": 3}, "PQ") == 0.0  # a real zero
    assert math.isnan(F._class_value({"PQ": 0.0, "TP": 0, "FP": 0, "FN": 0}, "PQ"))  # absent
    assert math.isnan(F._class_value({"PQ": None}, "PQ"))  # NaN as the trainer writes it
    assert math.isnan(F._class_value({"PQ": float("nan")}, "PQ"))
    assert math.isnan(F._class_value(None, "PQ"))
    assert math.isnan(F._class_value({"SQ": 0.5}, "PQ"))


def test_per_class_bars_with_nan_and_missing_classes(tmp_path):
    ours = _evaluated(0)
    other = json.loads(json.dumps(_evaluated(1)))
    other["classes"]["car"]["PQ"] = None
    del other["classes"]["bus"]
    ours["classes"]["barrier"]["PQ"] = float("nan")
    results = {"ours": ours, "baseline": other, "broken": {"PQ": float("nan")}}
    path = F.per_class_bars(tmp_path / "bars.png", results, title="per-class PQ")
    _png(path)
    path = F.per_class_bars(tmp_path / "iou.png", results, metric="IoU")
    _png(path)


def test_per_class_bars_other_space_and_no_methods(tmp_path):
    results = {"m": {"classes": {"road": {"IoU": 0.9}, "car": {"IoU": 0.4}}, "mIoU": 0.2}}
    _png(F.per_class_bars(tmp_path / "sem.png", results, metric="IoU", space=SEM13))
    _png(F.per_class_bars(tmp_path / "none.png", {}))


# --- training curves ------------------------------------------------------------------------------


def _write_jsonl(path, records, tail=""):
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    return path


def test_training_curves_from_two_runs(tmp_path):
    ours = _write_jsonl(
        tmp_path / "ours.jsonl",
        [
            {
                "epoch": e,
                "step": 10 * e,
                "train": {"task": 3.0 / e, "ot": 0.5 / e, "imn": 0.1},
                "source_val": {"PQ": 0.1 * e, "mIoU": 0.2 * e},
                "target_val": {"PQ": 0.05 * e, "mIoU": None},
            }
            for e in (1, 2, 3)
        ],
        tail='{"epoch": 4, "step": 4',  # a run killed mid-write
    )
    source_only = _write_jsonl(
        tmp_path / "source.jsonl",
        [
            {"epoch": 1, "step": 10, "train": {"task": 2.0}, "source_val": {"PQ": None}},
            {"epoch": 2, "step": 20, "train": {}, "source_val": {"PQ": 0.3}},
        ],
    )
    (tmp_path / "empty.jsonl").write_text("")
    runs = {
        "ours": ours,
        "source only": source_only,
        "empty": tmp_path / "empty.jsonl",
        "missing": tmp_path / "nope.jsonl",
    }
    path = F.training_curves(tmp_path / "curves.png", runs, title="K->N")
    _png(path, 9.0, 0.6 + 2.6 * 3)  # three axes: "ours" logged an OT loss

    # Without any adaptation loss there are two axes.
    path = F.training_curves(tmp_path / "two.png", {"source only": source_only})
    _png(path, 9.0, 0.6 + 2.6 * 2)
    # No usable run at all still gives a figure.
    _png(F.training_curves(tmp_path / "none.png", {"missing": tmp_path / "nope.jsonl"}))


def test_training_curves_rejects_a_corrupt_middle_line(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    with pytest.raises(DataError, match="line 2"):
        F.training_curves(tmp_path / "c.png", {"bad": bad})


# --- plain bars -----------------------------------------------------------------------------------


def test_bar_chart_with_errors_nan_and_negatives(tmp_path):
    values = {"raycast": 1.5, "intensity": 0.3, "shards": float("nan"), "gca": -0.2}
    errors = {"raycast": 0.2, "gca": 0.05}
    path = F.bar_chart(tmp_path / "t.png", values, "time (s)", title="timing", errors=errors)
    rgb = _png(path, 5.5, 4.2)
    # The first bar is drawn in the first method colour (tab10 blue).
    assert np.all(rgb == np.array([31, 119, 180], np.uint8), axis=-1).any()
    _png(F.bar_chart(tmp_path / "empty.png", {}, "gap closed (%)"))
