import numpy as np
import pytest
import torch

from adaptlps.train.losses import center_focal_loss, center_loss, lovasz_softmax, panoptic_loss


def _lovasz_reference(probs, labels, ignore=0):
    # Berman et al. 2018, Algorithm 1, one class at a time in plain numpy.
    C = probs.shape[1]
    p = probs.permute(0, 2, 3, 1).reshape(-1, C).numpy().astype(np.float64)
    y = labels.reshape(-1).numpy()
    p, y = p[y != ignore], y[y != ignore]
    losses = []
    for c in range(C):
        fg = (y == c).astype(np.float64)
        if fg.sum() == 0:
            continue
        err = np.abs(fg - p[:, c])
        order = np.argsort(-err, kind="stable")
        err, fg = err[order], fg[order]
        jac = []
        for i in range(1, len(fg) + 1):
            inter = fg.sum() - fg[:i].sum()
            union = fg.sum() + (1 - fg[:i]).sum()
            jac.append(1 - inter / union)
        grad = np.diff(np.concatenate([[0.0], jac]))
        losses.append(float(err @ grad))
    return np.mean(losses)


def test_lovasz_matches_the_per_class_algorithm():
    torch.manual_seed(0)
    probs = torch.randn(2, 5, 4, 6).softmax(1)
    labels = torch.randint(0, 5, (2, 4, 6))
    labels[0, 0] = 0
    assert lovasz_softmax(probs, labels).item() == pytest.approx(
        _lovasz_reference(probs, labels), abs=1e-5
    )


def test_lovasz_over_the_present_classes_only_with_their_gradient():
    # Labels use 2 of 6 classes: the loss is the reference's, and its gradient that of the
    # per-class algorithm in torch (nothing reaches the absent classes' errors).
    torch.manual_seed(1)
    logits = torch.randn(2, 6, 5, 7, requires_grad=True)
    labels = torch.where(torch.rand(2, 5, 7) > 0.5, 3, 1)
    labels[1, 0] = 0  # ignored
    probs = logits.softmax(1)
    loss = lovasz_softmax(probs, labels)
    assert loss.item() == pytest.approx(_lovasz_reference(probs.detach(), labels), abs=1e-5)
    (grad,) = torch.autograd.grad(loss, probs)
    p = probs.detach().clone().requires_grad_(True)
    flat, y = p.permute(0, 2, 3, 1).reshape(-1, 6), labels.reshape(-1)
    flat, y = flat[y != 0], y[y != 0]
    per_class = []
    for c in (1, 3):
        fg = (y == c).float()
        err, order = torch.sort((fg - flat[:, c]).abs(), descending=True)
        fg = fg[order]
        jac = 1 - (fg.sum() - fg.cumsum(0)) / (fg.sum() + (1 - fg).cumsum(0))
        per_class.append(err @ torch.cat([jac[:1], jac[1:] - jac[:-1]]))
    (want,) = torch.autograd.grad(torch.stack(per_class).mean(), p)
    assert torch.allclose(grad, want, atol=1e-7)
    assert grad[:, [0, 2, 4, 5]].abs().max() == 0


def test_lovasz_is_zero_for_a_perfect_prediction_and_safe_when_all_ignored():
    labels = torch.randint(1, 4, (1, 3, 5))
    probs = torch.nn.functional.one_hot(labels, 4).permute(0, 3, 1, 2).float()
    assert lovasz_softmax(probs, labels).item() == pytest.approx(0.0, abs=1e-6)
    assert lovasz_softmax(probs, torch.zeros_like(labels)).item() == 0.0


def _batch(B=2, C=6, H=4, W=8):
    torch.manual_seed(1)
    semantic = torch.randint(0, C, (B, H, W))
    instance = torch.where(semantic == 1, torch.ones_like(semantic), torch.zeros_like(semantic))
    return {
        "semantic": semantic,
        "instance": instance,
        "mask": semantic > 0,
        "center": torch.rand(B, 1, H, W),
        "offset": torch.randn(B, 2, H, W),
    }


def test_panoptic_loss_parts_and_gradients():
    batch = _batch()
    out = {
        "semantic_logits": torch.randn(2, 6, 4, 8, requires_grad=True),
        "center_logits": torch.randn(2, 1, 4, 8, requires_grad=True),
        "offset": torch.randn(2, 2, 4, 8, requires_grad=True),
    }
    things = torch.tensor([False, True, False, False, False, False])
    loss, logs = panoptic_loss(out, batch, torch.ones(6), things, offset_weight=0.5)
    assert set(logs) == {"ce", "lovasz", "center", "offset", "task"}
    assert loss.item() == pytest.approx(
        (logs["ce"] + logs["lovasz"] + logs["center"] + 0.5 * logs["offset"]).item(), rel=1e-6
    )
    loss.backward()
    assert all(out[k].grad.abs().sum() > 0 for k in out)
    # offsets are only supervised on instance pixels
    on = (batch["semantic"] == 1) & batch["mask"]
    assert (out["offset"].grad.abs().sum(1)[~on] == 0).all()
    sem_only, logs = panoptic_loss(out, batch, torch.ones(6), things, semantic_only=True)
    assert set(logs) == {"ce", "lovasz", "task"}


def test_all_ignored_batch_gives_a_finite_loss():
    batch = _batch()
    batch["semantic"].zero_()
    batch["mask"].zero_()
    out = {
        "semantic_logits": torch.randn(2, 6, 4, 8),
        "center_logits": torch.randn(2, 1, 4, 8),
        "offset": torch.randn(2, 2, 4, 8),
    }
    loss, _ = panoptic_loss(out, batch, torch.ones(6), torch.zeros(6, dtype=torch.bool))
    assert torch.isfinite(loss) and loss.item() == 0.0


def _heat_target(H=8, W=16):
    rows = torch.arange(H)[:, None].float()
    cols = torch.arange(W)[None].float()
    return torch.exp(-((rows - 3) ** 2 + (cols - 5) ** 2) / 8)[None, None]


def test_focal_centre_loss_rewards_a_confident_peak_over_a_flat_map():
    target = _heat_target()
    mask = torch.ones_like(target)
    logit = lambda p: torch.logit(torch.as_tensor(p))  # noqa: E731
    flat = torch.full_like(target, float(logit(0.115)))  # the old heatmap's level at centres
    peaked = torch.where(target == 1, logit(0.95), logit(0.01)).expand_as(target).clone()
    assert center_loss("focal", peaked, target, mask) < 0.2 * center_loss(
        "focal", flat, target, mask
    )
    # the gradient at the peak pushes it up even at 0.5 (no plateau below confident peaks)
    half = torch.where(target == 1, 0.0, float(logit(0.01))).expand_as(target).clone()
    half.requires_grad_(True)
    center_loss("focal", half, target, mask).backward()
    assert half.grad[target == 1].item() < 0
    # bce and mse fit the Gaussian itself: they prefer the flat map to the sharp peak, and are
    # lowest at the target
    exact = torch.logit(target.clamp(1e-4, 1 - 1e-4))
    for kind in ("bce", "mse"):
        assert center_loss(kind, peaked, target, mask) > center_loss(kind, flat, target, mask)
        assert center_loss(kind, exact, target, mask) < center_loss(kind, flat, target, mask)
    with pytest.raises(ValueError, match="centre loss"):
        center_loss("nope", flat, target, mask)


def test_focal_centre_loss_ignores_invalid_pixels():
    target = _heat_target()
    logits = torch.randn_like(target)
    mask = torch.ones_like(target)
    mask[..., 10:] = 0
    changed = logits.clone()
    changed[..., 10:] = 50.0  # confident false centres outside the mask
    assert center_focal_loss(logits, target, mask) == pytest.approx(
        center_focal_loss(changed, target, mask).item()
    )
