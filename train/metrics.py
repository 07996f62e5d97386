"""Panoptic quality and IoU, with the conventions of the reference PanopticEval.

The reference is semantic-kitti-api ``auxiliary/eval_np.py`` (``PanopticEval``), ported in
nuscenes-devkit ``eval/panoptic/panoptic_seg_evaluator.py``; this is an independent, vectorised
implementation that agrees with it to rounding (tests/train/test_metrics.py):

- points whose ground truth is the ignore class are removed before panoptic matching;
- a segment is a (class, instance id) pair within one scan, for stuff classes too, so a stuff
  class whose instance ids are all 0 forms one segment per scan;
- a predicted and a true segment of the same class match when their IoU is > 0.5 (unique);
- unmatched segments with fewer than ``min_points`` points count neither as FN nor as FP;
- per class SQ = sum IoU / TP, RQ = TP / (TP + FP/2 + FN/2), PQ = SQ x RQ (0 for a class
  without segments), then plain means over every class but ignore, whether it occurs or not;
  PQ-dagger is the mean of PQ over things and IoU over stuff;
- IoU from the confusion matrix of all points, with ground-truth-ignore points dropped.

Beyond the reference, each counted error says where it lies: a false positive the true class
under most of its points, a false negative the predicted class over most of its points (the
ignore class where most of it was predicted as nothing), so that spurious thing segments on
buildings and instances split in two are told apart.

Unlike the reference, ``add`` takes a batch of scans and keeps segments of different scans
apart (the reference's ``addBatch`` is called once per scan). ``compute`` also returns the same
means over the classes present (in the ground truth or the predictions), useful when a synthetic
dataset lacks some of the 16 classes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

EPS = 1e-15


class PanopticEvaluator:
    """Accumulates panoptic and semantic statistics over scans.

    Args:
        num_classes: number of class ids, the ignore class included.
        ignore_index: the class whose ground-truth points are not evaluated.
        things: thing class ids (for the things / stuff means and PQ-dagger).
        min_points: smallest unmatched segment counted as FP or FN.
        names: optional class names for ``compute()['classes']``.
    """

    def __init__(
        self,
        num_classes: int,
        ignore_index: int = 0,
        things: Sequence[int] = (),
        min_points: int = 15,
        names: Sequence[str] | None = None,
    ):
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.include = np.array([c for c in range(num_classes) if c != ignore_index], np.int64)
        self.things = np.array(sorted(set(things)), np.int64)
        self.stuff = np.setdiff1d(self.include, self.things)
        self.min_points = min_points
        self.names = list(names) if names is not None else [str(c) for c in range(num_classes)]
        self.reset()

    def reset(self) -> None:
        """Forget everything added."""
        C = self.num_classes
        self.confusion = np.zeros((C, C), np.int64)  # rows: prediction, cols: ground truth
        self.tp = np.zeros(C, np.int64)
        self.fp = np.zeros(C, np.int64)
        self.fn = np.zeros(C, np.int64)
        self.iou_sum = np.zeros(C, np.float64)
        self.seen = np.zeros(C, bool)
        self.fp_on = np.zeros((C, C), np.int64)  # rows: predicted class, cols: true class under it
        self.fn_as = np.zeros((C, C), np.int64)  # rows: true class, cols: predicted class over it
        self.scans = 0

    def add(self, pred_sem, pred_inst, gt_sem, gt_inst) -> None:
        """Add scans: arrays of one scan ``(N,)``, a batch ``(B, ...)``, or lists of scans.

        Args:
            pred_sem, pred_inst: predicted class and instance ids (non-negative integers).
            gt_sem, gt_inst: true class and instance ids.
        """
        scans = [_as_scans(a) for a in (pred_sem, pred_inst, gt_sem, gt_inst)]
        if len({len(s) for s in scans}) != 1:
            raise ValueError("add(): inputs hold different numbers of scans")
        sizes = [s.size for s in scans[0]]
        for s in scans[1:]:
            if [x.size for x in s] != sizes:
                raise ValueError("add(): prediction and ground truth differ in shape")
        p_sem, p_inst, g_sem, g_inst = (
            np.concatenate([x.reshape(-1) for x in s]).astype(np.int64) for s in scans
        )
        scan = np.repeat(np.arange(len(sizes)), sizes)
        self.scans += len(sizes)
        C = self.num_classes
        if p_sem.size and (min(p_sem.min(), g_sem.min()) < 0 or max(p_sem.max(), g_sem.max()) >= C):
            raise ValueError(f"add(): class ids must lie in 0..{C - 1}")

        # Semantic confusion over every point (ignore columns are zeroed in compute()).
        self.confusion += np.bincount(p_sem * C + g_sem, minlength=C * C).reshape(C, C)

        # Panoptic: drop ground-truth-ignore points, then segments per (scan, class, instance).
        keep = g_sem != self.ignore_index
        p_sem, p_inst, g_sem, g_inst, scan = (a[keep] for a in (p_sem, p_inst, g_sem, g_inst, scan))
        p_ok = p_sem != self.ignore_index
        self.seen |= np.bincount(g_sem, minlength=C).astype(bool)
        self.seen |= np.bincount(p_sem[p_ok], minlength=C).astype(bool)
        p_seg, p_area, p_cls = _segments(scan[p_ok], p_sem[p_ok], p_inst[p_ok], C)
        g_seg, g_area, g_cls = _segments(scan, g_sem, g_inst, C)

        # Intersections of same-class segment pairs, counted with one unique over pair keys.
        p_full = np.full(len(p_sem), -1, np.int64)
        p_full[p_ok] = p_seg
        both = (p_full >= 0) & (p_sem == g_sem)
        pairs, inter = np.unique(p_full[both] * len(g_area) + g_seg[both], return_counts=True)
        pi, gi = np.divmod(pairs, max(len(g_area), 1))
        iou = inter / (p_area[pi] + g_area[gi] - inter)
        match = iou > 0.5  # IoU > 0.5 makes matches unique (Kirillov et al., Theorem 1)
        cls = p_cls[pi[match]]
        self.tp += np.bincount(cls, minlength=C)
        self.iou_sum += np.bincount(cls, weights=iou[match], minlength=C)
        p_matched = np.zeros(len(p_area), bool)
        p_matched[pi[match]] = True
        g_matched = np.zeros(len(g_area), bool)
        g_matched[gi[match]] = True
        fn = ~g_matched & (g_area >= self.min_points)
        fp = ~p_matched & (p_area >= self.min_points)
        self.fn += np.bincount(g_cls[fn], minlength=C)
        self.fp += np.bincount(p_cls[fp], minlength=C)
        if fp.any():
            on = _majority(p_seg, g_sem[p_ok], len(p_area), C)
            self.fp_on += np.bincount(p_cls[fp] * C + on[fp], minlength=C * C).reshape(C, C)
        if fn.any():
            over = _majority(g_seg, p_sem, len(g_area), C)  # p_sem is ignore where not p_ok
            self.fn_as += np.bincount(g_cls[fn] * C + over[fn], minlength=C * C).reshape(C, C)

    def compute(self) -> dict:
        """The metrics so far.

        Returns:
            A dict of floats: ``PQ, SQ, RQ, mIoU, PQ_dagger`` (means over every class but
            ignore), ``PQ_th, SQ_th, RQ_th`` and ``PQ_st, SQ_st, RQ_st, mIoU_st``;
            ``present``: the same means over the classes that occurred;
            ``classes``: {name: {PQ, SQ, RQ, IoU, TP, FP, FN, FP_on, FN_as}} for every class
            but ignore; ``FP_on`` counts the false positives by the true class under most of
            each, ``FN_as`` the false negatives by the predicted class over most of each
            ({class name: count}, most first, classes with none left out).
        """
        tp = self.tp.astype(np.float64)
        sq = self.iou_sum / np.maximum(tp, EPS)
        rq = tp / np.maximum(tp + 0.5 * self.fp + 0.5 * self.fn, EPS)
        pq = sq * rq
        iou = self.iou_per_class()
        result = _means(pq, sq, rq, iou, self.include, self.things, self.stuff)
        seen = self.seen
        result["present"] = _means(
            pq,
            sq,
            rq,
            iou,
            self.include[seen[self.include]],
            self.things[seen[self.things]],
            self.stuff[seen[self.stuff]],
        )
        result["classes"] = {
            self.names[c]: {
                "PQ": float(pq[c]),
                "SQ": float(sq[c]),
                "RQ": float(rq[c]),
                "IoU": float(iou[c]),
                "TP": int(self.tp[c]),
                "FP": int(self.fp[c]),
                "FN": int(self.fn[c]),
                "FP_on": self._by_class(self.fp_on[c]),
                "FN_as": self._by_class(self.fn_as[c]),
            }
            for c in self.include
        }
        result["scans"] = self.scans
        return result

    def _by_class(self, counts: np.ndarray) -> dict[str, int]:
        order = np.argsort(-counts, kind="stable")
        return {self.names[k]: int(counts[k]) for k in order if counts[k] > 0}

    def iou_per_class(self) -> np.ndarray:
        """(C,) IoU of every class from the confusion matrix (ground-truth-ignore dropped)."""
        conf = self.confusion.astype(np.float64)
        conf[:, self.ignore_index] = 0
        tp = np.diag(conf)
        union = conf.sum(0) + conf.sum(1) - tp
        return tp / np.maximum(union, EPS)


def _as_scans(a) -> list[np.ndarray]:
    if isinstance(a, list | tuple):
        return [np.asarray(x) for x in a]
    a = np.asarray(a)
    if a.ndim <= 1:
        return [a]
    return list(a)


def _segments(scan, sem, inst, C):
    # Segment id of every point, with each segment's area and class. Instance ids are made
    # compact first, so the combined (scan, class, instance) key cannot overflow int64.
    if sem.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, compact = np.unique(inst, return_inverse=True)
    n = int(compact.max()) + 1
    key = (scan * C + sem) * n + compact.reshape(-1)
    uniq, seg, area = np.unique(key, return_inverse=True, return_counts=True)
    return seg.reshape(-1), area, (uniq // n) % C


def _majority(seg, cls, n_segments, C):
    # The most frequent class among each segment's points (ties: the higher class id); every
    # segment 0..n_segments-1 must have a point.
    pairs, count = np.unique(seg * C + cls, return_counts=True)
    segment, klass = np.divmod(pairs, C)
    order = np.lexsort((count, segment))  # by segment, then by count: each segment's top last
    segment, klass = segment[order], klass[order]
    last = np.r_[segment[1:] != segment[:-1], True]
    majority = np.zeros(n_segments, np.int64)
    majority[segment[last]] = klass[last]
    return majority


def _means(pq, sq, rq, iou, include, things, stuff) -> dict:
    def mean(x):
        return float(np.mean(x)) if len(x) else float("nan")

    return {
        "PQ": mean(pq[include]),
        "SQ": mean(sq[include]),
        "RQ": mean(rq[include]),
        "mIoU": mean(iou[include]),
        "PQ_dagger": mean(np.concatenate([pq[things], iou[stuff]])),
        "PQ_th": mean(pq[things]),
        "SQ_th": mean(sq[things]),
        "RQ_th": mean(rq[things]),
        "PQ_st": mean(pq[stuff]),
        "SQ_st": mean(sq[stuff]),
        "RQ_st": mean(rq[stuff]),
        "mIoU_st": mean(iou[stuff]),
    }
