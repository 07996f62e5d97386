import copy
import math

import pytest
import torch

from adaptlps.shared.errors import ConfigError
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.train.adapt import (
    INTENSITY_CHANNEL,
    Adapter,
    IntensityMappingNet,
    build_adapter,
    dann_lambda,
    entropy_loss,
    grad_reverse,
    histogram_matched,
    log_euclidean_coral,
    sym_logm,
)
from adaptlps.train.config import ModelConfig, TrainConfig
from adaptlps.train.model import PanopticNet

CAR = CHALLENGE16.index("car")
ROAD = CHALLENGE16.index("driveable_surface")
MANMADE = CHALLENGE16.index("manmade")
SMALL = ModelConfig(width=8, decoder_width=16, head_width=8)


def batch(seed, B=2, H=16, W=128, intensity_scale=1.0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(B, 5, H, W, generator=g)
    image[:, INTENSITY_CHANNEL] *= intensity_scale
    mask = torch.rand(B, H, W, generator=g) > 0.1
    image = image * mask[:, None]
    semantic = torch.full((B, H, W), ROAD)
    semantic[:, : H // 3] = MANMADE
    instance = torch.zeros((B, H, W), dtype=torch.long)
    semantic[:, 6:10, 10:40], instance[:, 6:10, 10:40] = CAR, 1
    semantic[:, 6:9, 70:80], instance[:, 6:9, 70:80] = CAR, 2
    semantic = torch.where(mask, semantic, 0)
    instance = torch.where(mask, instance, 0)
    xyz = image[:, 1:4].clone()
    return {"image": image, "xyz": xyz, "mask": mask, "semantic": semantic, "instance": instance}


def setup(method, **changes):
    torch.manual_seed(0)
    cfg = TrainConfig(method=method, model=SMALL, **changes)
    model = PanopticNet(cfg.model, CHALLENGE16.num_classes)
    adapter = build_adapter(cfg, model)
    return cfg, model, adapter


def run_step(model, adapter, progress=0.5, tgt=None):
    src = batch(0)
    tgt = batch(1, intensity_scale=0.5) if tgt is None else tgt
    src_out = model(src["image"])
    tgt_out = model(adapter.prepare_target(tgt["image"]))
    return adapter.loss(src_out, tgt_out, src, tgt, progress)


def test_no_adapter_for_source_only_and_oracle():
    for method in ("source-only", "oracle"):
        assert build_adapter(TrainConfig(method=method, model=SMALL), PanopticNet(SMALL)) is None


@pytest.mark.parametrize("method", ["adaptlps", "gca", "udabp"])
def test_loss_backpropagates_into_model_and_imn(method):
    _, model, adapter = setup(method)
    assert isinstance(adapter, Adapter)
    loss, logs = run_step(model, adapter)
    assert loss.dim() == 0 and torch.isfinite(loss) and loss > 0
    assert all(math.isfinite(v) for v in logs.values())
    loss.backward()
    encoder = model.stages[0][0].conv1.weight.grad
    assert encoder is not None and encoder.abs().sum() > 0
    # IMN's last layer starts at zero, so only it has a gradient at the first step.
    assert adapter.imn.out.weight.grad.abs().sum() > 0
    if method == "udabp":
        assert all(p.grad is not None for p in adapter.domain_heads.parameters())


def test_ms_fsot_alone_trains_imn_end_to_end():
    # With imn_weight = 0 (the paper's IMN) the gradient reaches IMN through MS-FSOT only.
    cfg = TrainConfig(method="adaptlps", model=SMALL, imn_weight=0.0)
    torch.manual_seed(0)
    model = PanopticNet(cfg.model, CHALLENGE16.num_classes)
    adapter = Adapter(cfg, model.feature_channels, CHALLENGE16.things)
    loss, logs = run_step(model, adapter)
    assert "imn" not in logs and logs["ot"] > 0
    loss.backward()
    assert adapter.imn.out.weight.grad.abs().sum() > 0


def test_adaptlps_logs_and_switches():
    _, model, adapter = setup("adaptlps")
    _, logs = run_step(model, adapter, progress=1.0)
    for s in (4, 8, 16, 32):
        assert logs[f"ot_s{s}"] > 0 and logs[f"ot_n{s}"] > 0
    assert logs["ot_mass"] > 0

    # Every ablation switch does what it says.
    def logs_of(**changes):
        torch.manual_seed(0)
        cfg, model, adapter = setup("adaptlps", **changes)
        loss, logs = run_step(model, adapter, progress=0.3)
        assert torch.isfinite(loss), changes
        return cfg, adapter, logs

    cfg, _, base = logs_of()
    counts = lambda logs: [logs[f"ot_n{s}"] for s in (4, 8, 16, 32)]  # noqa: E731
    _, _, random = logs_of(ias=False)  # random samples fill the cap at every scale
    assert counts(random) == [cfg.ot_max_samples] * 4 and counts(base) != counts(random)
    _, _, full = logs_of(ias_curriculum=False)  # IAS at once, not 30% of the way
    assert counts(full) == counts(base) and full["ot_s4"] != base["ot_s4"]
    _, adapter, no_imn = logs_of(imn=False)
    assert adapter.imn is None and "imn" not in no_imn and "imn" in base
    image = torch.randn(1, 5, 8, 32)
    assert adapter.prepare_target(image) is image
    _, _, imn_only = logs_of(ms_fsot=False, imn=True)
    assert set(imn_only) == {"imn"}
    _, _, two = logs_of(ot_scales=(8, 32), ot_scale_weights=(1.0, 0.5))
    assert {k for k in two if k.startswith("ot_s")} == {"ot_s8", "ot_s32"}
    assert two["ot"] == pytest.approx(two["ot_s8"] + 0.5 * two["ot_s32"], rel=1e-5)
    _, _, semantic = logs_of(semantic_only=True)  # class-based sampling, no instances
    assert counts(semantic) != counts(base)


def test_target_labels_are_never_read():
    _, model, adapter = setup("adaptlps")
    tgt = batch(1)
    garbage = dict(tgt, semantic=torch.full_like(tgt["semantic"], 99), instance=-tgt["instance"])
    bare = {"image": tgt["image"], "mask": tgt["mask"], "xyz": tgt["xyz"]}
    values = []
    for t in (tgt, garbage, bare):
        torch.manual_seed(5)
        loss, _ = run_step(model, copy.deepcopy(adapter), tgt=t)  # IMN's fit is state
        values.append(float(loss.detach()))
    assert values[0] == values[1] == values[2]


def test_histogram_matching_is_the_monotone_map_and_keeps_ties():
    g = torch.Generator().manual_seed(0)
    original = torch.randint(0, 20, (5000,), generator=g).float()  # quantised, many ties
    reference = torch.randn(8000, generator=g) * 2 + 5
    mapped = histogram_matched(original, reference)
    order = original.argsort()
    assert torch.all(mapped[order].diff() >= 0)  # keeps the order
    for v in (0.0, 7.0, 19.0):
        assert mapped[original == v].unique().numel() == 1  # equal inputs, equal outputs
    # the distribution is the reference's: quantiles of a tie-free input match
    smooth = histogram_matched(torch.rand(4000, generator=g), reference)
    q = torch.tensor([0.1, 0.5, 0.9])
    assert torch.allclose(smooth.quantile(q), reference.quantile(q), atol=0.1)
    # an affine input is mapped back exactly (up to the sampling of the reference)
    back = histogram_matched(reference * 0.25 - 3, reference)
    assert torch.allclose(back, reference, atol=1e-5)


def test_imn_affine_fit_takes_the_first_fit_whole_then_averages():
    imn = IntensityMappingNet(4)
    raw = torch.linspace(-3.5, -2.5, 200)
    imn.fit_affine(raw, 2 * raw + 6.5)
    assert float(imn.gain) == pytest.approx(2.0, abs=1e-4)
    assert float(imn.shift) == pytest.approx(6.5, abs=1e-3)
    out = raw[None, None, None] + imn(raw[None, None, None])  # the conv part starts at zero
    assert torch.allclose(out.flatten(), 2 * raw + 6.5, atol=1e-3)
    imn.fit_affine(raw, raw, momentum=0.1)  # the identity, seen once more
    assert float(imn.gain) == pytest.approx(0.9 * 2 + 0.1, abs=1e-4)
    assert int(imn.fits) == 2


def test_imn_loss_pulls_target_intensity_onto_the_source_distribution():
    _, model, adapter = setup("adaptlps", ms_fsot=False)
    src, tgt = batch(0), batch(1, intensity_scale=0.25)
    tgt["image"][:, INTENSITY_CHANNEL] -= 3 * tgt["mask"]
    before = tgt["image"][:, INTENSITY_CHANNEL][tgt["mask"]]
    src_out = model(src["image"])
    tgt_out = model(adapter.prepare_target(tgt["image"]))
    loss, logs = adapter.loss(src_out, tgt_out, src, tgt, 0.5)
    assert logs["imn"] > 5  # 3 standard deviations off
    with torch.no_grad():
        mapped = adapter.prepare_target(tgt["image"])[:, INTENSITY_CHANNEL][tgt["mask"]]
    src_i = src["image"][:, INTENSITY_CHANNEL][src["mask"]]
    gap_after, gap_before = (abs(float(x.mean() - src_i.mean())) for x in (mapped, before))
    assert gap_after < 0.05 < gap_before
    assert float(mapped.std()) == pytest.approx(float(src_i.std()), rel=0.05)


def test_imn_starts_as_identity_and_touches_only_valid_intensity():
    _, _, adapter = setup("adaptlps")
    tgt = batch(1)
    assert torch.equal(adapter.prepare_target(tgt["image"]), tgt["image"])
    with torch.no_grad():
        adapter.imn.out.bias.fill_(0.5)
    out = adapter.prepare_target(tgt["image"])
    changed = (out != tgt["image"]).any(1)
    assert torch.equal(changed, tgt["mask"])
    assert torch.equal(out[:, :INTENSITY_CHANNEL], tgt["image"][:, :INTENSITY_CHANNEL])
    _, _, plain = setup("adaptlps", imn=False)
    assert plain.prepare_target(tgt["image"]) is tgt["image"]


def test_gradient_reversal_flips_and_scales():
    x = torch.randn(5, requires_grad=True)
    weights = torch.randn(5)
    (grad_reverse(x, 0.3) * weights).sum().backward()
    assert torch.allclose(x.grad, -0.3 * weights)
    y = torch.randn(5)
    assert torch.equal(grad_reverse(y, 2.0), y)


def test_dann_schedule():
    assert dann_lambda(0.0) == 0.0
    values = [dann_lambda(p) for p in (0.0, 0.1, 0.5, 1.0)]
    assert values == sorted(values) and values[-1] > 0.999
    assert math.isclose(dann_lambda(0.1), 2 / (1 + math.exp(-1)) - 1)


def test_udabp_uses_the_schedule():
    _, model, adapter = setup("udabp")
    _, logs = run_step(model, adapter, progress=0.2)
    assert math.isclose(logs["grl_lambda"], dann_lambda(0.2))
    _, model, adapter = setup("udabp", udabp_warmup=False)
    _, logs = run_step(model, adapter, progress=0.2)
    assert logs["grl_lambda"] == 1.0


def test_gca_zero_for_identical_inputs_positive_otherwise():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 12, generator=g)
    assert float(log_euclidean_coral(x, x.clone())) == 0.0
    y = torch.randn(200, 12, generator=g) * torch.linspace(0.5, 2.0, 12)
    assert float(log_euclidean_coral(x, y)) > 0.01
    # Rank-deficient covariances (fewer samples than channels) stay finite with the floor.
    few = x[:5].requires_grad_(True)
    value = log_euclidean_coral(few, y[:7])
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(few.grad).all()


def test_sym_logm_gradient():
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(4, 4, generator=g, dtype=torch.float64))
    a = (q * torch.tensor([0.3, 0.8, 1.5, 2.4], dtype=torch.float64)) @ q.T
    assert torch.autograd.gradcheck(
        lambda m: sym_logm(0.5 * (m + m.T), 1e-6), (a.requires_grad_(),)
    )
    # Repeated eigenvalues (the identity) have a finite derivative: d log(A) = dA at A = I.
    eye = torch.eye(3, dtype=torch.float64, requires_grad=True)
    direction = torch.randn(3, 3, dtype=torch.float64, generator=g)
    direction = direction + direction.T
    (sym_logm(eye, 1e-6) * direction).sum().backward()
    assert torch.allclose(eye.grad, direction)


def test_entropy_loss():
    logits = torch.zeros(1, 5, 2, 2)
    assert math.isclose(float(entropy_loss(logits, None)), math.log(4), rel_tol=1e-6)
    logits[:, 2] = 50.0
    assert float(entropy_loss(logits, torch.ones(1, 2, 2, dtype=torch.bool))) < 1e-6


def test_bad_scales_raise():
    cfg = TrainConfig(method="adaptlps", model=SMALL)
    with pytest.raises(ConfigError, match="strides"):
        Adapter(cfg, {4: 8, 8: 8}, CHALLENGE16.things)
