import importlib.util
from pathlib import Path

import numpy as np
import pytest

from adaptlps.train.cli import format_table
from adaptlps.train.metrics import PanopticEvaluator, _majority

IGNORE, PERSON, DOG, GRASS, SKY = range(5)


def _reference_module():
    # The devkit's package __init__ imports its heavy dependencies; load only the evaluator file.
    spec = importlib.util.find_spec("nuscenes")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = (
        Path(spec.submodule_search_locations[0]) / "eval" / "panoptic" / "panoptic_seg_evaluator.py"
    )
    if not path.is_file():
        return None
    module_spec = importlib.util.spec_from_file_location("_nuscenes_panoptic_ref", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


def _toy_scene():
    """Kirillov et al. 2019, Fig. 3, as points: person segments 3 TP, 1 FN, 1 FP; plus stuff.

    Person: g1 (100 points) vs p1 covering 90 of them and 10 grass points (IoU 90/110);
    g2 (50) predicted exactly (IoU 1); g3 (60) vs p3 covering 45 of it (IoU 0.75), the other 15
    predicted grass; g4 (40) predicted as a dog (person FN, dog FP); p4 on 30 grass points (FP).
    Grass 400 points, sky 200, and 20 ignore points predicted as person (removed).
    """
    gs, gi, ps, pi = [], [], [], []

    def add(n, g_sem, g_inst, p_sem, p_inst):
        gs.append(np.full(n, g_sem)), gi.append(np.full(n, g_inst))
        ps.append(np.full(n, p_sem)), pi.append(np.full(n, p_inst))

    add(90, PERSON, 1, PERSON, 11)
    add(10, PERSON, 1, GRASS, 0)  # g1's other 10 points are missed
    add(10, GRASS, 0, PERSON, 11)  # ... and p1 spills onto 10 grass points
    add(50, PERSON, 2, PERSON, 12)
    add(45, PERSON, 3, PERSON, 13)
    add(15, PERSON, 3, GRASS, 0)
    add(40, PERSON, 4, DOG, 5)
    add(30, GRASS, 0, PERSON, 14)
    add(400 - 40, GRASS, 0, GRASS, 0)
    add(200, SKY, 0, SKY, 0)
    add(20, IGNORE, 0, PERSON, 15)
    return [np.concatenate(a) for a in (ps, pi, gs, gi)]


def test_toy_example_of_the_panoptic_paper():
    ev = PanopticEvaluator(
        5,
        IGNORE,
        things=(PERSON, DOG),
        min_points=1,
        names=["void", "person", "dog", "grass", "sky"],
    )
    ev.add(*_toy_scene())
    out = ev.compute()
    person = out["classes"]["person"]
    assert (person["TP"], person["FP"], person["FN"]) == (3, 1, 1)
    sq_person = (90 / 110 + 1.0 + 0.75) / 3
    assert person["SQ"] == pytest.approx(sq_person, abs=1e-12)
    assert person["RQ"] == pytest.approx(3 / (3 + 0.5 + 0.5), abs=1e-12)
    assert person["PQ"] == pytest.approx(sq_person * 0.75, abs=1e-12)
    dog = out["classes"]["dog"]
    assert (dog["TP"], dog["FP"], dog["FN"], dog["PQ"]) == (0, 1, 0, 0.0)
    # grass: 400 true points, 360 of them predicted grass, and 10 + 15 person points predicted grass
    grass_iou = 360 / (400 + 25)
    assert out["classes"]["grass"]["PQ"] == pytest.approx(grass_iou, abs=1e-12)
    assert out["classes"]["sky"]["PQ"] == 1.0
    pq = [sq_person * 0.75, 0.0, grass_iou, 1.0]
    assert out["PQ"] == pytest.approx(np.mean(pq), abs=1e-12)
    assert out["PQ_th"] == pytest.approx(np.mean(pq[:2]), abs=1e-12)
    assert out["PQ_st"] == pytest.approx(np.mean(pq[2:]), abs=1e-12)
    # IoU: the ignore points predicted as person do not count against person.
    person_iou = (90 + 50 + 45) / (100 + 50 + 60 + 40 + 10 + 30)
    assert person["IoU"] == pytest.approx(person_iou, abs=1e-12)
    assert out["PQ_dagger"] == pytest.approx(np.mean([pq[0], 0.0, grass_iou, 1.0]), abs=1e-12)


def test_each_error_says_where_it_lies():
    names = ["void", "person", "dog", "grass", "sky"]
    ev = PanopticEvaluator(5, IGNORE, things=(PERSON, DOG), min_points=1, names=names)
    ev.add(*_toy_scene())
    c = ev.compute()["classes"]
    # p4 lies on grass; g4 was predicted a dog, which is the dog's false positive on a person.
    assert (c["person"]["FP_on"], c["person"]["FN_as"]) == ({"grass": 1}, {"dog": 1})
    assert (c["dog"]["FP_on"], c["dog"]["FN_as"]) == ({"person": 1}, {})
    # A second scan: a person split in two (the larger part matches, the smaller is a false
    # positive on a person), and one predicted as nothing at all (a false negative as void).
    sem = np.array([PERSON] * 100 + [PERSON] * 30 + [GRASS] * 50)
    inst = np.array([1] * 100 + [2] * 30 + [0] * 50)
    p_sem = np.array([PERSON] * 100 + [IGNORE] * 30 + [GRASS] * 50)
    p_inst = np.array([7] * 70 + [8] * 30 + [0] * 80)
    ev.add(p_sem, p_inst, sem, inst)
    c = ev.compute()["classes"]
    assert c["person"]["FP_on"] == {"grass": 1, "person": 1}
    assert c["person"]["FN_as"] == {"dog": 1, "void": 1}
    assert (c["person"]["FP"], c["person"]["FN"]) == (2, 2)  # as many as they say where
    assert "FN as void 1, dog 1" in format_table(ev.compute(), things=(PERSON, DOG))


def test_majority_is_each_segments_most_frequent_class_ties_to_the_higher_id():
    rng = np.random.default_rng(7)
    seg = np.r_[np.arange(40), rng.integers(0, 40, 400)]  # every segment has a point
    cls = rng.integers(0, 4, len(seg))
    got = _majority(seg, cls, 40, 4)
    for s in range(40):
        counts = np.bincount(cls[seg == s], minlength=4)
        assert got[s] == np.flatnonzero(counts == counts.max())[-1], s


def test_min_points_spares_small_unmatched_segments_but_not_small_matches():
    gt_sem = np.array([1] * 5 + [1] * 3 + [2] * 20)
    gt_inst = np.array([1] * 5 + [2] * 3 + [0] * 20)
    pred_sem = np.array([1] * 5 + [2] * 3 + [2] * 20)
    pred_inst = np.array([7] * 5 + [0] * 3 + [0] * 20)
    ev = PanopticEvaluator(3, 0, things=(1,), min_points=4)
    ev.add(pred_sem, pred_inst, gt_sem, gt_inst)
    c = ev.compute()["classes"]["1"]
    assert (c["TP"], c["FN"], c["FP"]) == (1, 0, 0)  # the 3-point miss is below min_points
    ev = PanopticEvaluator(3, 0, things=(1,), min_points=2)
    ev.add(pred_sem, pred_inst, gt_sem, gt_inst)
    assert ev.compute()["classes"]["1"]["FN"] == 1
    ev = PanopticEvaluator(3, 0, things=(1,), min_points=50)  # matches count whatever their size
    ev.add(pred_sem, pred_inst, gt_sem, gt_inst)
    assert ev.compute()["classes"]["1"]["TP"] == 1


def test_iou_of_exactly_half_is_not_a_match():
    # IoU must exceed 0.5: 2 shared points out of a union of 4.
    ev = PanopticEvaluator(3, 0, things=(1,), min_points=1)
    ev.add(
        np.array([1, 1, 2, 2]),
        np.array([1, 1, 0, 0]),
        np.array([1, 1, 1, 1]),
        np.array([3, 3, 3, 3]),
    )
    c = ev.compute()["classes"]["1"]
    assert (c["TP"], c["FP"], c["FN"]) == (0, 1, 1)


def test_absent_classes_count_as_zero_in_the_mean_but_not_in_present():
    ev = PanopticEvaluator(4, 0, things=(1,), min_points=1)
    sem = np.array([1, 1, 2, 2])
    inst = np.array([1, 1, 0, 0])
    ev.add(sem, inst, sem, inst)
    out = ev.compute()
    assert out["PQ"] == pytest.approx(2 / 3)  # class 3 never occurs: PQ 0 in the plain mean
    assert out["present"]["PQ"] == 1.0
    assert out["mIoU"] == pytest.approx(2 / 3)


def test_batch_keeps_scans_apart_and_equals_adding_one_by_one():
    rng = np.random.default_rng(3)
    scans = []
    for _ in range(3):
        gs = np.sort(rng.integers(0, 5, 400))
        gi = np.where(gs <= 2, rng.integers(1, 3, 400), 0)
        ps, pi = gs.copy(), gi.copy()
        noise = rng.random(400) < 0.2
        ps[noise] = rng.integers(0, 5, noise.sum())
        scans.append((ps, pi, gs, gi))
    batch = PanopticEvaluator(5, 0, things=(1, 2), min_points=3)
    batch.add(*(np.stack([s[k] for s in scans]) for k in range(4)))
    single = PanopticEvaluator(5, 0, things=(1, 2), min_points=3)
    for s in scans:
        single.add(*s)
    a, b = batch.compute(), single.compute()
    assert (
        a["PQ"] == pytest.approx(b["PQ"], abs=1e-12) and a["mIoU"] == b["mIoU"] and batch.scans == 3
    )
    assert (batch.tp == single.tp).all() and (batch.fp == single.fp).all()
    assert (batch.fp_on == single.fp_on).all() and (batch.fn_as == single.fn_as).all()
    # The same instance id in two scans is two segments: a perfect scan added twice as a batch
    # gives twice its segments as TPs, the two concatenated into one scan only once.
    sem, inst = scans[0][2], scans[0][3]
    per_class = np.bincount(_segment_classes(sem, inst), minlength=5)
    two = PanopticEvaluator(5, 0, things=(1, 2), min_points=1)
    two.add([sem, sem], [inst, inst], [sem, sem], [inst, inst])
    assert (two.tp == 2 * per_class).all() and per_class.sum() > 3
    merged = PanopticEvaluator(5, 0, things=(1, 2), min_points=1)
    both_sem, both_inst = np.concatenate([sem, sem]), np.concatenate([inst, inst])
    merged.add(both_sem, both_inst, both_sem, both_inst)
    assert (merged.tp == per_class).all()


def _segment_classes(sem, inst):
    keep = sem != 0
    pairs = np.unique(np.stack([sem[keep], inst[keep]]), axis=1)
    return pairs[0]


def test_bad_inputs_raise():
    ev = PanopticEvaluator(3, 0)
    with pytest.raises(ValueError, match="class ids"):
        ev.add(np.array([3]), np.array([0]), np.array([1]), np.array([0]))
    with pytest.raises(ValueError, match="shape"):
        ev.add(np.array([1, 1]), np.array([0, 0]), np.array([1]), np.array([0]))


@pytest.mark.parametrize("trial", range(6))
def test_agrees_with_the_reference_panoptic_eval(trial):
    ref = _reference_module()
    if ref is None:
        pytest.skip("nuscenes-devkit not importable (it pins numpy<2; see the trainer's note)")
    rng = np.random.default_rng(100 + trial)
    C = 17
    min_points = int(rng.integers(1, 40))
    reference = ref.PanopticEval(C, ignore=[0], min_points=min_points)
    ours = PanopticEvaluator(C, 0, things=range(1, 11), min_points=min_points)
    for _ in range(3):
        n = int(rng.integers(500, 4000))
        gs = rng.integers(0, C, n)
        gi = rng.integers(0, 6, n) * (gs <= 10)
        order = np.argsort(gs * 10 + gi, kind="stable")  # contiguous segments, so some match
        gs, gi = gs[order], gi[order]
        ps, pi = gs.copy(), gi.copy()
        flip = rng.random(n) < rng.uniform(0, 0.5)
        ps[flip] = rng.integers(0, C, flip.sum())
        flip = rng.random(n) < rng.uniform(0, 0.5)
        pi[flip] = rng.integers(0, 6, flip.sum())
        reference.addBatch(ps, pi, gs, gi)
        ours.add(ps, pi, gs, gi)
    PQ, SQ, RQ, pq, sq, rq = reference.getPQ()
    miou, iou = reference.getSemIoU()
    out = ours.compute()
    assert out["PQ"] == pytest.approx(PQ, abs=1e-6)
    assert out["SQ"] == pytest.approx(SQ, abs=1e-6)
    assert out["RQ"] == pytest.approx(RQ, abs=1e-6)
    assert out["mIoU"] == pytest.approx(miou, abs=1e-6)
    for c in range(1, C):
        got = out["classes"][str(c)]
        assert (got["PQ"], got["SQ"], got["RQ"], got["IoU"]) == pytest.approx(
            (pq[c], sq[c], rq[c], iou[c]), abs=1e-6
        )
    things = [pq[c] for c in range(1, 11)]
    stuff_iou = [iou[c] for c in range(11, C)]
    assert out["PQ_dagger"] == pytest.approx(np.mean(things + stuff_iou), abs=1e-6)
    assert reference.pan_tp.sum() > 0  # the random scenes do produce matches
    # Every counted error says where it lies, once.
    assert (ours.fp_on.sum(1) == reference.pan_fp).all() and ours.fp.sum() > 0
    assert (ours.fn_as.sum(1) == reference.pan_fn).all() and ours.fn.sum() > 0
