import itertools

import pytest
import torch

from adaptlps.train.config import CPU_MODEL, GPU_MODEL, ModelConfig
from adaptlps.train.model import PanopticNet, count_parameters


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return PanopticNet(ModelConfig(width=4, decoder_width=8, head_width=8), num_classes=17)


@pytest.mark.parametrize(
    ("H", "W", "rows"), [(32, 256, (16, 8, 8, 8)), (64, 128, (32, 16, 16, 16))]
)
def test_output_shapes_and_strides(tiny, H, W, rows):
    out = tiny(torch.randn(2, 5, H, W))
    for (stride, feature), h in zip(sorted(out["features"].items()), rows, strict=True):
        assert feature.shape == (2, 8, h, W // stride), stride  # width / stride, rows capped at /4
    assert out["pre_logits"].shape == (2, 8, H, W)
    assert out["semantic_logits"].shape == (2, 17, H, W)
    assert out["offset"].shape == (2, 3, H, W)  # metric offsets (x, y, z)
    assert (
        out["center"].shape == (2, 1, H, W)
        and 0 <= out["center"].min()
        and out["center"].max() <= 1
    )
    assert torch.allclose(out["center"], torch.sigmoid(out["center_logits"]))


def test_odd_sizes_keep_full_resolution(tiny):
    out = tiny(torch.randn(1, 5, 30, 250))
    assert out["semantic_logits"].shape[-2:] == (30, 250)


def test_first_batch_norm_is_the_stem():
    model = PanopticNet(CPU_MODEL)
    first = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert first is model.first_bn is model.bn_layers()[0]
    assert model.first_bn.num_features == CPU_MODEL.width


def test_model_sizes():
    cpu, gpu = count_parameters(PanopticNet(CPU_MODEL)), count_parameters(PanopticNet(GPU_MODEL))
    assert 0.15e6 < cpu < 0.4e6 and gpu > 5 * cpu


def test_gradients_reach_every_parameter(tiny):
    out = tiny(torch.randn(2, 5, 32, 64))
    loss = sum(out[k].mean() for k in ("semantic_logits", "center", "offset"))
    loss = loss + sum(f.mean() for f in out["features"].values())
    loss.backward()
    missing = [n for n, p in tiny.named_parameters() if p.grad is None]
    assert not missing
    tiny.zero_grad(set_to_none=True)


def test_the_strided_shortcut_is_a_strided_1x1_convolution():
    from adaptlps.train.model import PointwiseStrided

    torch.manual_seed(0)
    cases = [(16, 32, (2, 2)), (16, 16, (1, 2)), (32, 48, (2, 1))]
    for (cin, cout, stride), (H, W) in itertools.product(cases, ((16, 64), (15, 33))):
        ours = PointwiseStrided(cin, cout, 1, stride, bias=False)
        plain = torch.nn.Conv2d(cin, cout, 1, stride, bias=False)
        plain.load_state_dict(ours.state_dict())
        x = torch.randn(2, cin, H, W).to(memory_format=torch.channels_last)
        x.requires_grad_()
        y, y_ref = ours(x), plain(x)
        assert y.shape == y_ref.shape and torch.equal(y, y_ref)
        g = torch.randn_like(y)
        (gx, gw), (gx_ref, gw_ref) = (
            torch.autograd.grad(out, (x, conv.weight), g)
            for out, conv in ((y, ours), (y_ref, plain))
        )
        assert torch.equal(gx, gx_ref)
        if H % 2 == 0 and W % 2 == 0:  # the network's sizes: bit for bit
            assert torch.equal(gw, gw_ref)
        else:  # the weight gradient summed in another order
            torch.testing.assert_close(gw, gw_ref, rtol=1e-5, atol=1e-5 * gw_ref.abs().max())


def test_a_narrow_channels_last_model_trains(tmp_path):
    # oneDNN's strided 1x1 backward with < 16 channels aborts the process on AVX-512 CPUs; the
    # shortcut avoids it. In a child process, so that a regression fails this test alone.
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from adaptlps.train.config import ModelConfig\n"
        "from adaptlps.train.model import PanopticNet\n"
        "m = PanopticNet(ModelConfig(width=8, decoder_width=16, head_width=8))\n"
        "m = m.to(memory_format=torch.channels_last)\n"
        "x = torch.randn(2, 5, 32, 128).to(memory_format=torch.channels_last)\n"
        "for _ in range(3):\n"
        "    out = m(x)\n"
        "    sum(v.square().mean() for v in out.values() if torch.is_tensor(v)).backward()\n"
        "print('trained')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and "trained" in done.stdout, done.stderr[-500:]
