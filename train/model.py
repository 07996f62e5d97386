"""The range-image panoptic network: a residual encoder-decoder with semantic and instance heads.

A proposal-free design after Milioto et al. (IROS 2020) and Panoptic-DeepLab: the decoder's
full-resolution output feeds a semantic classifier, a centre heatmap and per-pixel offsets to the
instance centre; post-processing (postprocess.py) groups thing pixels into instances.

Downsampling: along the width by 2 per encoder stage (output strides 2, 4, 8, 16, 32); along the
rows by half the output stride, at most ``row_stride_cap`` (4 by default), because range images
have only 32 or 64 rows. A 32 x 1024 input gives feature maps of 32x512, 16x256, 8x128, 8x64 and
8x32. Any size works (the decoder upsamples to each skip's size), but W divisible by 32 and H by
the row cap avoid uneven borders.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import nn

from adaptlps.train.config import ModelConfig, TrainConfig

STRIDES = (2, 4, 8, 16, 32)
FEATURE_STRIDES = (4, 8, 16, 32)


def _row_total(stride: int, cap: int) -> int:
    # Total downsampling along the rows at an output stride: half of it, capped.
    return min(max(stride // 2, 1), cap)


def _conv_bn(cin: int, cout: int, kernel: int = 3, stride=(1, 1)) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class PointwiseStrided(nn.Conv2d):
    """A strided 1x1 convolution, computed as the subsampling and then a 1x1 convolution.

    The same numbers as ``nn.Conv2d(cin, cout, 1, stride)``, and the same parameters: forward and
    both gradients bit for bit where the stride divides the image (the network's sizes); else the
    weight gradient is summed in another order (float rounding). It avoids a fault of oneDNN on
    AVX-512 CPUs (torch 2.13): the backward pass of a strided channels-last 1x1 convolution of
    fewer than 16 channels corrupts the heap (``free(): invalid next size``, the process aborts).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        rows, cols = self.stride
        return F.conv2d(x[:, :, ::rows, ::cols], self.weight, self.bias)


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and an identity (or 1x1 projection) shortcut."""

    def __init__(self, cin: int, cout: int, stride=(1, 1)):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = None
        if cin != cout or tuple(stride) != (1, 1):
            self.shortcut = nn.Sequential(
                PointwiseStrided(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        skip = x if self.shortcut is None else self.shortcut(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(y)) + skip, inplace=True)


class PanopticNet(nn.Module):
    """Range-image encoder-decoder with semantic, centre and offset heads.

    Args:
        cfg: widths and depths.
        num_classes: classes including the ignore class 0 (17 for challenge16).
        in_channels: 5 (range, x, y, z, intensity).
        offset_dims: 3 for metric offsets (radial, tangential, up in metres, in each pixel's own
            frame: data.to_local), 2 for pixel offsets (row, col).

    The first module of ``modules()`` with batch norm is ``stem[1]`` (``first_bn``): it normalises
    the first convolution of the raw input, the layer PDC-Lite recalibrates on target data.
    """

    def __init__(
        self, cfg: ModelConfig, num_classes: int = 17, in_channels: int = 5, offset_dims: int = 3
    ):
        super().__init__()
        self.cfg = cfg
        self.num_classes = num_classes
        w, d, D, Dh = cfg.width, cfg.depth, cfg.decoder_width, cfg.head_width
        self.stem = _conv_bn(in_channels, w)
        chans = [w] + [w * m for m in cfg.stage_mults]
        stages = []
        for k, stride in enumerate(STRIDES):
            row_stride = _row_total(stride, cfg.row_stride_cap) // _row_total(
                stride // 2, cfg.row_stride_cap
            )
            blocks = [ResidualBlock(chans[k], chans[k + 1], (row_stride, 2))]
            blocks += [ResidualBlock(chans[k + 1], chans[k + 1]) for _ in range(d - 1)]
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        # Decoder: lateral 1x1 projections of every encoder level, fused top-down (upsample + add)
        # and refined by a 3x3 convolution at each level; D channels down to stride 4, then Dh.
        dec = [Dh, Dh] + [D] * (len(chans) - 2)  # channels at strides 1, 2, 4, ..., 32
        self.laterals = nn.ModuleList(
            _conv_bn(c, n, kernel=1) for c, n in zip(chans, dec, strict=True)
        )
        self.refine = nn.ModuleList(_conv_bn(n, n) for n in dec[:-1])
        self.narrow = _conv_bn(D, Dh, kernel=1)  # stride 4 -> 2: D to Dh channels
        self.semantic_head = nn.Conv2d(Dh, num_classes, 1)
        self.instance_head = nn.Sequential(_conv_bn(Dh, Dh), nn.Conv2d(Dh, 1 + offset_dims, 1))
        # Start the centre heatmap near 0 (sigmoid(-4) ~ 0.02), as most pixels are no centre.
        with torch.no_grad():
            self.instance_head[1].bias.zero_()
            self.instance_head[1].bias[0] = -4.0
        self.feature_channels = dict.fromkeys(FEATURE_STRIDES, D)

    @property
    def first_bn(self) -> nn.BatchNorm2d:
        """The first batch-norm layer (PDC-Lite recalibrates it)."""
        return self.stem[1]

    def bn_layers(self) -> list[nn.modules.batchnorm._BatchNorm]:
        """Every batch-norm layer in forward order (first = ``first_bn``)."""
        return [m for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]

    def forward(self, image: torch.Tensor) -> dict:
        """Run the network.

        Args:
            image: (B, 5, H, W) float, normalised channels (data.py).

        Returns:
            A dict:
            ``features``: {4, 8, 16, 32: (B, decoder_width, h_s, w_s)} decoder features at each
            output stride along the width (32 is the projected bottleneck);
            ``pre_logits``: (B, head_width, H, W) decoder output before the classifier;
            ``semantic_logits``: (B, num_classes, H, W);
            ``center``: (B, 1, H, W) centre heatmap in [0, 1] (sigmoid applied);
            ``center_logits``: (B, 1, H, W) the same before the sigmoid (for the loss);
            ``offset``: (B, offset_dims, H, W) offsets to the instance centre: (radial,
            tangential, up) in metres in each pixel's frame, or (row, col) in pixels.
        """
        skips = [self.stem(image)]
        for stage in self.stages:
            skips.append(stage(skips[-1]))
        # Top-down: strides 32 -> 1.
        x = self.laterals[-1](skips[-1])
        features = {32: x}
        for k in range(len(skips) - 2, -1, -1):
            lateral = self.laterals[k](skips[k])
            if k == 1:
                x = self.narrow(x)
            x = F.interpolate(x, size=lateral.shape[-2:], mode="bilinear", align_corners=False)
            x = self.refine[k](x + lateral)
            stride = 2**k
            if stride in FEATURE_STRIDES:
                features[stride] = x
        instance = self.instance_head(x)
        return {
            "features": {s: features[s] for s in FEATURE_STRIDES},
            "pre_logits": x,
            "semantic_logits": self.semantic_head(x),
            # The sigmoid in float32: under bf16 autocast a flat heatmap rounds into plateaus
            # whose equal maxima all survive non-maximum suppression and split instances.
            "center": torch.sigmoid(instance[:, :1].float()),
            "center_logits": instance[:, :1],
            "offset": instance[:, 1:],
        }


def build_model(cfg: TrainConfig, num_classes: int) -> PanopticNet:
    """The network of a run: its model preset and the offset kind of its instance targets."""
    return PanopticNet(cfg.model, num_classes, offset_dims=3 if cfg.offsets == "metric" else 2)


def memory_format(cfg: TrainConfig) -> torch.memory_format:
    """The layout of the run's images and convolution weights (``cfg.channels_last``)."""
    return torch.channels_last if cfg.channels_last else torch.contiguous_format


def autocast(cfg: TrainConfig, device: torch.device):
    """The run's mixed precision: bf16 autocast on CUDA with ``cfg.amp``, else a no-op context."""
    if cfg.amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
