import pytest
import torch
from torch import nn

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.train.calibration import batch_norm_layers, recalibrate_bn
from adaptlps.train.config import ModelConfig
from adaptlps.train.model import PanopticNet


def tiny_net():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(5, 4, 3, padding=1),
        nn.BatchNorm2d(4),
        nn.ReLU(),
        nn.Conv2d(4, 6, 3, padding=1),
        nn.BatchNorm2d(6),
        nn.ReLU(),
        nn.Conv2d(6, 3, 1),
        nn.BatchNorm2d(3),
    )


def target_batches(n=4, shift=2.0, scale=3.0, shape=(2, 5, 16, 64)):
    g = torch.Generator().manual_seed(1)
    return [shift + scale * torch.randn(shape, generator=g) for _ in range(n)]


def buffers(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_pdc_lite_changes_only_the_first_batch_norm():
    model = tiny_net()
    before = buffers(model)
    batches = target_batches()
    model.train()
    recalibrate_bn(model, batches, mode="first")
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"1.running_mean", "1.running_var", "1.num_batches_tracked"}
    # The statistics are the average of the per-batch statistics of the first conv's output.
    with torch.no_grad():
        outs = [model[0](x) for x in batches]
    mean = torch.stack([o.mean((0, 2, 3)) for o in outs]).mean(0)
    var = torch.stack([o.var((0, 2, 3), unbiased=True) for o in outs]).mean(0)
    assert torch.allclose(after["1.running_mean"], mean, atol=1e-5)
    assert torch.allclose(after["1.running_var"], var, rtol=1e-4)
    assert model.training and all(m.training for m in model.modules())
    assert all(m.momentum == 0.1 for m in batch_norm_layers(model))


def test_pdc_changes_every_batch_norm_progressively():
    model = tiny_net()
    before = buffers(model)
    batches = target_batches()
    model.eval()
    recalibrate_bn(model, iter(batches), mode="all")  # a one-shot iterator is fine too
    after = model.state_dict()
    for name in ("1", "4", "7"):
        assert not torch.equal(before[f"{name}.running_mean"], after[f"{name}.running_mean"])
    params = [k for k in before if "running" not in k and "num_batches" not in k]
    assert all(torch.equal(before[k], after[k]) for k in params)
    # Layer 4 was calibrated on activations normalised with layer 1's new statistics.
    with torch.no_grad():
        outs = [model[3](model[2](model[1](model[0](x)))) for x in batches]
    mean = torch.stack([o.mean((0, 2, 3)) for o in outs]).mean(0)
    assert torch.allclose(after["4.running_mean"], mean, atol=1e-5)
    assert not model.training and not any(m.training for m in model.modules())


def test_a_factory_of_iterables_is_reiterated():
    batches = target_batches(n=3)
    a, b = tiny_net(), tiny_net()
    recalibrate_bn(a, lambda: iter(batches), mode="all")
    recalibrate_bn(b, batches, mode="all")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_early_exit_gives_the_same_statistics():
    batches = target_batches(n=3)
    a, b = tiny_net(), tiny_net()
    recalibrate_bn(a, batches, mode="all", early_exit=True)
    recalibrate_bn(b, batches, mode="all", early_exit=False)
    for k, v in a.state_dict().items():
        assert torch.allclose(v.float(), b.state_dict()[k].float(), atol=1e-6), k


def test_prepare_max_batches_and_dict_batches():
    batches = [{"image": x, "mask": x[:, 0] > 0} for x in target_batches(n=4)]
    a, b = tiny_net(), tiny_net()
    recalibrate_bn(a, batches, mode="first", prepare=lambda x: 2 * x, max_batches=2)
    recalibrate_bn(b, [2 * d["image"] for d in batches[:2]], mode="first")
    assert torch.allclose(a[1].running_mean, b[1].running_mean)
    assert int(a[1].num_batches_tracked) == 2


def test_no_batches_leaves_the_statistics():
    model = tiny_net()
    before = buffers(model)
    with pytest.raises(AdaptLPSError, match="no target batch"):
        recalibrate_bn(model, [], mode="first")
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    with pytest.raises(AdaptLPSError, match="mode"):
        recalibrate_bn(model, target_batches(1), mode="some")


def test_panoptic_net_first_bn():
    model = PanopticNet(ModelConfig(width=8, decoder_width=8, head_width=8), num_classes=17)
    first = batch_norm_layers(model)[0]
    assert first is model.first_bn
    before = buffers(model)
    recalibrate_bn(model, target_batches(n=2, shape=(2, 5, 16, 64)), mode="first")
    after = model.state_dict()
    changed = {k.rsplit(".", 1)[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"stem.1"}
    recalibrate_bn(model, target_batches(n=2, shape=(2, 5, 16, 64)), mode="all")
    after_all = model.state_dict()
    means = [k for k in before if k.endswith("running_mean")]
    assert all(not torch.equal(before[k], after_all[k]) for k in means)


def test_domain_statistics_keep_target_batches_off_the_source_statistics():
    from adaptlps.train.calibration import DomainStatistics

    torch.manual_seed(0)
    model = PanopticNet(ModelConfig(width=8, decoder_width=8, head_width=8), num_classes=17)
    model.train()
    stats = DomainStatistics(model)
    first = model.first_bn
    source_mean = first.running_mean.clone()
    assert torch.equal(stats.mean_0, source_mean)  # starts from the model's statistics
    target = torch.randn(2, 5, 16, 64) * 3 + 2  # a shifted, wider target domain
    with stats.swapped_in(model):
        model(target)
    assert torch.equal(first.running_mean, source_mean)  # the source statistics are untouched
    assert not torch.equal(stats.mean_0, source_mean)  # the target ones moved
    # evaluation on the target: a copy that normalises with the target statistics
    evaluated = stats.applied_to(model)
    assert torch.equal(evaluated.first_bn.running_mean, stats.mean_0)
    assert torch.equal(model.first_bn.running_mean, source_mean)
    stats.reset_from(model)
    assert torch.equal(stats.mean_0, source_mean)
