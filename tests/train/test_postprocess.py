import numpy as np
import pytest
import torch

from adaptlps.train.data import to_local
from adaptlps.train.postprocess import knn_refine, panoptic_from_outputs, to_points

CAR, ROAD = 1, 2


def _scene():
    """Two cars on a road; centres at (2, 3) and (2, 12); offsets point to them exactly."""
    H, W, C = 6, 16, 3
    sem = torch.full((H, W), ROAD)
    sem[1:4, 1:6] = CAR
    sem[1:4, 10:15] = CAR
    logits = torch.nn.functional.one_hot(sem, C).permute(2, 0, 1).float()[None] * 5
    heat = torch.zeros(1, 1, H, W)
    heat[0, 0, 2, 3] = 0.9
    heat[0, 0, 2, 12] = 0.8
    heat[0, 0, 2, 4] = 0.5  # suppressed by non-maximum suppression
    rows = torch.arange(H)[:, None].float().expand(H, W)
    cols = torch.arange(W)[None].float().expand(H, W)
    centre_col = torch.where(cols < 8, torch.tensor(3.0), torch.tensor(12.0))
    offset = torch.stack([2.0 - rows, centre_col - cols])[None]
    return logits, heat, offset, sem


def test_two_cars_become_two_instances_and_road_none():
    logits, heat, offset, sem = _scene()
    s, i = panoptic_from_outputs(logits, heat, offset, things=(CAR,), threshold=0.1, nms_kernel=3)
    assert (s[0] == sem).all()
    left, right = i[0, 1:4, 1:6], i[0, 1:4, 10:15]
    assert left.unique().numel() == 1 and right.unique().numel() == 1 and left[0, 0] != right[0, 0]
    assert (left > 0).all() and (right > 0).all()
    assert (i[0][sem == ROAD] == 0).all()


def test_ignore_class_is_never_predicted_and_mask_zeroes_outside():
    logits, heat, offset, sem = _scene()
    logits[:, 0] = 100.0  # the ignore logit wins everywhere but must not be chosen
    mask = torch.ones(1, 6, 16, dtype=torch.bool)
    mask[0, 0] = False
    s, i = panoptic_from_outputs(logits, heat, offset, (CAR,), mask=mask)
    assert (s[0, 1:] > 0).all() and (s[0, 0] == 0).all() and (i[0, 0] == 0).all()


def test_threshold_top_k_and_no_centres():
    logits, heat, offset, _ = _scene()
    _, i = panoptic_from_outputs(logits, heat, offset, (CAR,), threshold=0.85)
    assert set(i.unique().tolist()) == {0, 1}  # only the 0.9 centre survives: one instance
    _, i = panoptic_from_outputs(logits, heat, offset, (CAR,), top_k=1)
    assert set(i.unique().tolist()) == {0, 1}
    _, i = panoptic_from_outputs(logits, heat * 0, offset, (CAR,))
    assert (i == 0).all()


def test_majority_vote_makes_instances_one_class():
    logits, heat, offset, sem = _scene()
    logits = torch.cat([logits, torch.zeros(1, 1, 6, 16)], 1)  # class 3: another thing
    logits[0, 3, 1, 1] = 50.0  # one pixel of the left car looks like class 3
    s, i = panoptic_from_outputs(logits, heat, offset, (CAR, 3))
    assert s[0, 1, 1] == CAR
    s, _ = panoptic_from_outputs(logits, heat, offset, (CAR, 3), majority_vote=False)
    assert s[0, 1, 1] == 3


def test_batched_equals_one_by_one():
    torch.manual_seed(0)
    logits, heat, offset = (
        torch.randn(3, 4, 8, 20),
        torch.rand(3, 1, 8, 20),
        torch.randn(3, 2, 8, 20) * 3,
    )
    s, i = panoptic_from_outputs(logits, heat, offset, (1, 2), threshold=0.5)
    for b in range(3):
        s1, i1 = panoptic_from_outputs(
            logits[b : b + 1], heat[b : b + 1], offset[b : b + 1], (1, 2), threshold=0.5
        )
        assert (s1[0] == s[b]).all() and (i1[0] == i[b]).all()
    assert (i[~((s == 1) | (s == 2))] == 0).all()


def test_to_points_shares_pixels_and_drops_nothing_silently():
    sem = np.array([[1, 2], [3, 4]])
    inst = np.array([[5, 0], [0, 6]])
    row = np.array([0, 0, 1, 1, -1])
    col = np.array([0, 0, 1, 0, -1])
    s, i = to_points(sem, inst, row, col)
    assert s.tolist() == [1, 1, 4, 3, 0] and i.tolist() == [5, 5, 6, 0, 0]


def test_metric_offsets_group_by_points_not_pixels():
    # Two cars side by side in the image, one 5 m and one 30 m away: metric votes separate them
    # even where a pixel's vote would land between the two centres in the image.
    H, W = 4, 12
    logits = torch.zeros(1, 3, H, W)
    logits[0, CAR] = 5.0
    heat = torch.zeros(1, 1, H, W)
    heat[0, 0, 1, 2], heat[0, 0, 2, 8] = 0.9, 0.8
    xyz = torch.zeros(1, 3, H, W)
    xyz[0, 0, :, :6], xyz[0, 0, :, 6:] = 5.0, 30.0
    xyz[0, 1] = torch.linspace(-1, 1, W)
    world = torch.zeros(1, 3, H, W)
    world[0, 1] = -xyz[0, 1] + torch.where(torch.arange(W) < 6, -0.5, 0.5)  # to each car's y
    offset = to_local(world[0], xyz[0])[None]  # offsets live in each pixel's own frame
    s, i = panoptic_from_outputs(logits, heat, offset, (CAR,), nms_kernel=3, xyz=xyz)
    left, right = i[0, :, :6], i[0, :, 6:]
    assert left.unique().numel() == 1 and right.unique().numel() == 1
    assert left[0, 0] != right[0, 0] and (i > 0).all()
    with pytest.raises(ValueError, match="xyz"):
        panoptic_from_outputs(logits, heat, offset, (CAR,))


def test_metric_centres_lie_on_thing_pixels():
    H, W = 4, 8
    logits = torch.zeros(1, 3, H, W)
    logits[0, ROAD] = 5.0
    logits[0, CAR, :, :4] = 10.0
    heat = torch.zeros(1, 1, H, W)
    heat[0, 0, 1, 6] = 0.9  # a peak on road: no centre for metric offsets
    xyz = torch.randn(1, 3, H, W)
    _, i = panoptic_from_outputs(logits, heat, torch.zeros(1, 3, H, W), (CAR,), xyz=xyz)
    assert (i == 0).all()
    heat[0, 0, 1, 1] = 0.5
    _, i = panoptic_from_outputs(logits, heat, torch.zeros(1, 3, H, W), (CAR,), xyz=xyz)
    assert (i[0, :, :4] == 1).all() and (i[0, :, 4:] == 0).all()


def test_centres_that_vote_for_one_point_merge_and_neighbours_do_not():
    # One near car spans the left 8 columns and carries two heatmap peaks; its offsets point
    # near its centre, each pixel's vote 30% of the way back to its own point (as a network's
    # do), so the two peaks vote 0.5 m apart. A second car's votes land 1.3 m away. Without
    # merging the near car splits in two; with a 1 m radius it is one instance, and the second
    # car stays its own.
    H, W = 4, 12
    logits = torch.zeros(1, 3, H, W)
    logits[0, CAR] = 5.0
    heat = torch.zeros(1, 1, H, W)
    heat[0, 0, 1, 1], heat[0, 0, 2, 6], heat[0, 0, 1, 10] = 0.9, 0.7, 0.8
    xyz = torch.zeros(1, 3, H, W)
    xyz[0, 0] = 6.0
    xyz[0, 1] = torch.linspace(-2, 2, W)
    near = torch.arange(W) < 8
    centre_y = torch.where(near, -0.6, 0.9)  # the two cars' centres, 1.5 m apart
    world = torch.zeros(1, 3, H, W)
    world[0, 1] = torch.where(near, 0.7, 1.0) * (centre_y - xyz[0, 1])
    offset = to_local(world[0], xyz[0])[None]
    _, split = panoptic_from_outputs(logits, heat, offset, (CAR,), nms_kernel=3, xyz=xyz)
    assert split[0, :, :8].unique().numel() == 2  # the near car, split between two peaks
    _, merged = panoptic_from_outputs(
        logits, heat, offset, (CAR,), nms_kernel=3, xyz=xyz, merge_radius=1.0
    )
    assert merged[0, :, :8].unique().numel() == 1 and merged[0, :, 8:].unique().numel() == 1
    assert merged[0, 0, 0] != merged[0, 0, 11] and (merged > 0).all()
    _, too_wide = panoptic_from_outputs(
        logits, heat, offset, (CAR,), nms_kernel=3, xyz=xyz, merge_radius=2.0
    )
    assert too_wide.unique().numel() == 1  # a radius beyond the gap joins the neighbours too


def test_knn_refine_gives_back_the_labels_that_bled_across_a_depth_edge():
    PED, WALL = 1, 2
    H, W = 6, 12
    ranges = torch.full((1, H, W), 10.0)  # a wall at 10 m ...
    ranges[0, 1:5, 4:7] = 5.0  # ... and a pedestrian 5 m in front of it
    truth = torch.where(ranges == 5.0, PED, WALL)
    predicted = truth.clone()
    predicted[0, 2, 7] = PED  # the pedestrian bled onto the wall behind it
    predicted[0, 0, 0] = PED  # and one wall pixel is noise
    mask = torch.ones(1, H, W, dtype=torch.bool)
    refined = knn_refine(predicted, ranges, mask, k=5, window=5, cutoff=1.0)
    assert torch.equal(refined, truth)
    # A pixel without a return neither changes nor votes.
    predicted = truth.clone()
    mask[0, 1:5, 8:10] = False
    predicted[0, 1:5, 8:10] = PED
    refined = knn_refine(predicted, ranges, mask)
    assert torch.equal(refined[mask], truth[mask]) and (refined[0, 1:5, 8:10] == PED).all()
    # Alone at its depth (every neighbour beyond the cutoff), a pixel keeps its own label.
    ranges[0, 3, 10] = 30.0
    predicted[0, 3, 10] = PED
    assert knn_refine(predicted, ranges, mask)[0, 3, 10] == PED
    # Ties keep the pixel's own label: k = 2, itself against one neighbour of another class.
    one = torch.tensor([[[PED, WALL]]])
    flat = torch.tensor([[[1.0, 1.0]]])
    assert torch.equal(knn_refine(one, flat, torch.ones(1, 1, 2, dtype=torch.bool), k=2), one)


def test_knn_refinement_inside_the_panoptic_post_processing():
    logits, heat, offset, sem = _scene()
    H, W = sem.shape
    xyz = torch.zeros(1, 3, H, W)
    xyz[0, 0] = 10.0  # every pixel 10 m away: the refinement may change only isolated noise
    noisy = logits.clone()
    noisy[0, :, 5, 8] = torch.tensor([0.0, 5.0, 0.0])  # one road pixel comes out as car
    plain, _ = panoptic_from_outputs(noisy, heat, offset, (CAR,), xyz=None)
    assert plain[0, 5, 8] == CAR
    refined, _ = panoptic_from_outputs(noisy, heat, offset, (CAR,), xyz=xyz, knn=5)
    assert refined[0, 5, 8] == ROAD and torch.equal(refined[0], sem)
    with pytest.raises(ValueError, match="kNN"):
        panoptic_from_outputs(noisy, heat, offset, (CAR,), knn=5)
