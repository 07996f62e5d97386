"""Domain adaptation in training: AdaptLPS (IMN, MS-FSOT with IAS) and the GCA and UDABP baselines.

The loop asks :func:`build_adapter` for an :class:`Adapter` (None for source-only and oracle),
optimises its parameters with the model's, feeds target images through
:meth:`Adapter.prepare_target` and adds :meth:`Adapter.loss` to the task loss. The returned loss is
already weighted (``ot_weight``, ``gca_weight``, ...). Target labels are never read: the adapter
keeps only ``image`` and ``mask`` of the target batch and uses the network's predictions.

Methods (paper III-A.3, III-B; DESIGN.md section 7):

* ``adaptlps``: IMN (``imn``) on the target intensity; MS-FSOT (``ms_fsot``) at ``ot_scales`` with
  per-scale weights, cost = squared feature distance + squared distance of the pre-logits pooled
  to that scale, unbalanced Sinkhorn without gradient, loss sum(plan * cost); IAS (``ias``) with
  the linear curriculum (``ias_curriculum``) and the stuff/thing mask, else random sampling;
  class-based sampling when ``semantic_only``.
* ``gca``: log-Euclidean (geodesic) correlation alignment of the feature covariances at
  ``ot_scales`` (eigenvalue floor, exact Daleckii-Krein gradient of the matrix log) plus entropy
  minimisation of the target's semantic predictions (Morerio et al. 2018).
* ``udabp``: a per-location domain classifier on the features at ``ot_scales`` behind a gradient
  reversal layer (Ganin and Lempitsky 2015), with the DANN schedule lambda = 2/(1+exp(-10 p)) - 1
  when ``udabp_warmup``; the classifier, new in a fine-tuning run, learns at ``udabp_lr_scale``
  times the run's rate, and its loss has DANN's full weight. Over 200 kitti -> nuscenes steps
  its accuracy rose to 0.63 by step 40 and was driven back to 0.57-0.61 over steps 100-200
  (0.577 at the end, loss 2.73; chance 4 ln 2 = 2.77); at the run's rate and weight 0.1 it
  crept to 0.61 and stayed there.

IMN is available to every adapting method. Besides the end-to-end gradient it gets through the
alignment losses, it is trained to regress the monotone 1-D optimal transport map of the target
intensities onto the source's (histogram matching within the batch; ``imn_weight``, default 1; 0
gives the paper's end-to-end-only IMN). Without it IMN would receive no gradient at all in the
ablation's M3/M4 (IMN without MS-FSOT). Its affine part is a running least-squares fit of that
map (like batch-norm statistics), the encoder-decoder learns the rest by gradient.

Every knob is a TrainConfig field, read from the run's config (no defaults of its own here);
``ot_max_samples`` caps the samples per domain and scale (IAS gives every pair ``cap // pairs``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from adaptlps.shared.errors import ConfigError
from adaptlps.shared.labels import label_space
from adaptlps.train.calibration import DomainStatistics
from adaptlps.train.config import ADAPT_METHODS, NO_ADAPTER, TrainConfig
from adaptlps.train.data import INTENSITY_CHANNEL
from adaptlps.train.ot import fsot_feature_cost, ms_fsot_loss
from adaptlps.train.sampling import (
    curriculum_sample,
    downsample_labels,
    downsample_valid,
    random_sample,
)

__all__ = [
    "Adapter",
    "IntensityMappingNet",
    "build_adapter",
    "dann_lambda",
    "entropy_loss",
    "grad_reverse",
    "histogram_matched",
    "log_euclidean_coral",
    "sym_logm",
]


# --- IMN ---------------------------------------------------------------------------------------


class IntensityMappingNet(nn.Module):
    """A small encoder-decoder predicting a residual for the intensity channel (paper III-A.3).

    Two downsampling levels (width by 2, then both by 2) and a U-Net style decoder, plus a
    pointwise affine term; the last convolution and the affine term start at zero, so IMN starts
    as the identity map I_t->s = I_t.

    Args:
        width: channels of the first level (the second has twice as many).
    """

    def __init__(self, width: int = 16):
        super().__init__()
        w = width
        self.enc1 = nn.Sequential(nn.Conv2d(1, w, 3, 1, 1), nn.ReLU(inplace=True))
        self.enc2 = nn.Sequential(nn.Conv2d(w, 2 * w, 3, (1, 2), 1), nn.ReLU(inplace=True))
        self.enc3 = nn.Sequential(nn.Conv2d(2 * w, 2 * w, 3, 2, 1), nn.ReLU(inplace=True))
        self.dec2 = nn.Sequential(nn.Conv2d(4 * w, w, 3, 1, 1), nn.ReLU(inplace=True))
        self.dec1 = nn.Sequential(nn.Conv2d(2 * w, w, 3, 1, 1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(w, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        # A pointwise affine calibration, gain * I + shift, in front of the encoder-decoder: a
        # sensor's intensity curve is mostly per return, and a gradient step cannot move it far
        # (nuScenes' intensities sit about 3 standard deviations below KITTI's). It is fitted,
        # like batch-norm statistics, as a running least-squares fit of the monotone transport
        # map (``fit_affine``); the convolutions learn what is left by gradient.
        self.register_buffer("gain", torch.ones(()))
        self.register_buffer("shift", torch.zeros(()))
        self.register_buffer("fits", torch.zeros((), dtype=torch.long))

    def forward(self, intensity: torch.Tensor) -> torch.Tensor:
        """The residual IMN(I_t).

        Args:
            intensity: (B, 1, H, W) target intensity channel (normalised as the model sees it).

        Returns:
            (B, 1, H, W) residual to add to it.
        """
        calibrated = self.gain * intensity + self.shift
        e1 = self.enc1(calibrated)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False)
        d2 = self.dec2(torch.cat([d2, e2], 1))
        d1 = F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False)
        d1 = self.dec1(torch.cat([d1, e1], 1))
        return calibrated - intensity + self.out(d1)

    @torch.no_grad()
    def fit_affine(self, raw: torch.Tensor, goal: torch.Tensor, momentum: float = 0.1) -> None:
        """Move the affine calibration towards the least-squares fit goal ~ gain * raw + shift.

        The first fit is taken whole, later ones as a running average with ``momentum``. The
        buffers are replaced, never changed in place (autograd may hold the old ones).

        Args:
            raw: (N,) target intensities (normalised as the model sees them).
            goal: (N,) what they should become (``histogram_matched``).
        """
        if raw.numel() < 2:
            return
        raw, goal = raw.float(), goal.float()
        var = raw.var(unbiased=False)
        cov = ((raw - raw.mean()) * (goal - goal.mean())).mean()
        gain = cov / var if var > 1e-12 else torch.ones_like(var)
        shift = goal.mean() - gain * raw.mean()
        m = 1.0 if int(self.fits) == 0 else momentum
        self.gain = torch.lerp(self.gain, gain.to(self.gain), m)
        self.shift = torch.lerp(self.shift, shift.to(self.shift), m)
        self.fits = self.fits + 1


def histogram_matched(original: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """The monotone 1-D transport map of ``original`` onto ``reference``'s distribution.

    Each value goes to the reference quantile at its own mid-rank (ties share one rank, so equal
    inputs get equal outputs): F_ref^-1(F_orig(x)), estimated on the two samples. This is the
    optimal transport map between two 1-D distributions, so it moves every intensity as little as
    the distribution change allows and keeps their order.

    Args:
        original: (N,) values to map.
        reference: (M,) samples of the distribution to map onto.

    Returns:
        (N,) mapped values, without gradient.
    """
    original, reference = original.detach(), reference.detach()
    n, m = original.numel(), reference.numel()
    if n == 0 or m == 0:
        return original.clone()
    ordered = original.sort().values
    lo = torch.searchsorted(ordered, original, side="left")
    hi = torch.searchsorted(ordered, original, side="right")
    fraction = (lo + hi - 1).to(original.dtype) / (2 * max(n - 1, 1))
    ref = reference.sort().values
    pos = fraction.clamp(0, 1) * (m - 1)
    below = pos.floor().long()
    above = (below + 1).clamp(max=m - 1)
    w = pos - below.to(pos.dtype)
    return ref[below] * (1 - w) + ref[above] * w


def _intensity_loss(mapped: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    # Regression of IMN's output onto the monotone transport map of the target intensities to
    # the source's. Matching only the marginal distribution (sorting the *outputs*) lets IMN
    # permute intensities between pixels, e.g. give the road the brightness of the cars.
    if mapped.numel() == 0:
        return mapped.sum() * 0.0
    return ((mapped - goal) ** 2).mean()


# --- gradient reversal -------------------------------------------------------------------------


class _GradReverse(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, lam):
        ctx.lam = lam
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.lam * grad, None


def grad_reverse(x: torch.Tensor, lam: float = 1.0) -> torch.Tensor:
    """Identity forward, gradient times -lam backward (the gradient reversal layer).

    Args:
        x: any tensor.
        lam: the reversal's scale (>= 0).

    Returns:
        x, unchanged, whose backward multiplies the incoming gradient by ``-lam``.
    """
    return _GradReverse.apply(x, float(lam))


def dann_lambda(progress: float, gamma: float = 10.0) -> float:
    """The DANN warm-up schedule 2 / (1 + exp(-gamma p)) - 1, from 0 at p = 0 towards 1."""
    return 2.0 / (1.0 + math.exp(-gamma * float(progress))) - 1.0


class _DomainClassifier(nn.Module):
    # Per-location two-layer 1x1-conv classifier: source (0) vs target (1).
    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[:, 0]


# --- GCA ---------------------------------------------------------------------------------------


class _SymLogm(torch.autograd.Function):
    # log of a symmetric matrix with eigenvalues floored, and its exact derivative by the
    # Daleckii-Krein formula: d f(A) = V (L o (V^T dA V)) V^T with L_ij the divided differences
    # (f(l_i) - f(l_j)) / (l_i - l_j), f'(l_i) on (near) ties. torch's eigh backward divides by
    # l_i - l_j and returns inf/NaN when eigenvalues repeat, as floored ones do.
    @staticmethod
    def forward(ctx, a, floor):
        lam, vec = torch.linalg.eigh(a)
        ctx.save_for_backward(lam, vec)
        ctx.floor = floor
        return (vec * lam.clamp_min(floor).log()[..., None, :]) @ vec.transpose(-1, -2)

    @staticmethod
    def backward(ctx, grad):
        lam, vec = ctx.saved_tensors
        floor = ctx.floor
        f = lam.clamp_min(floor).log()
        fp = torch.where(lam > floor, 1.0 / lam.clamp_min(floor), 0.0)
        dl = lam[..., :, None] - lam[..., None, :]
        df = f[..., :, None] - f[..., None, :]
        scale = torch.maximum(lam.abs()[..., :, None], lam.abs()[..., None, :]).clamp_min(floor)
        tie = dl.abs() <= 1e-9 * scale
        div = torch.where(
            tie, 0.5 * (fp[..., :, None] + fp[..., None, :]), df / dl.masked_fill(tie, 1)
        )
        g = 0.5 * (grad + grad.transpose(-1, -2))
        inner = vec.transpose(-1, -2) @ g @ vec
        return vec @ (div * inner) @ vec.transpose(-1, -2), None


def sym_logm(a: torch.Tensor, floor: float = 1e-4) -> torch.Tensor:
    """Matrix logarithm of a symmetric (covariance) matrix with eigenvalues floored at ``floor``.

    Args:
        a: (..., d, d) symmetric.
        floor: eigenvalues below it are raised to it (keeps the log finite for rank-deficient
            covariances); their derivative is 0.

    Returns:
        (..., d, d) log(a), with an exact, tie-safe gradient.
    """
    return _SymLogm.apply(a, float(floor))


def log_euclidean_coral(src: torch.Tensor, tgt: torch.Tensor, floor: float = 1e-4) -> torch.Tensor:
    """Log-Euclidean (geodesic) correlation alignment ||log C_s - log C_t||_F^2 / d.

    Computed in float64 (eigendecompositions of near-singular covariances).

    Args:
        src: (n, d) source features (n >= 2).
        tgt: (m, d) target features (m >= 2).
        floor: eigenvalue floor of the covariances.

    Returns:
        Scalar float32; exactly 0 for identical inputs.
    """
    d = src.shape[1]
    with torch.autocast(device_type=src.device.type, enabled=False):
        logs = [sym_logm(_covariance(x.double()), floor) for x in (src, tgt)]
        value = ((logs[0] - logs[1]) ** 2).sum() / d
    return value.float()


def _covariance(x: torch.Tensor) -> torch.Tensor:
    x = x - x.mean(0, keepdim=True)
    return x.T @ x / max(x.shape[0] - 1, 1)


def entropy_loss(logits: torch.Tensor, mask: torch.Tensor | None, ignore_index: int = 0):
    """Mean per-pixel entropy (nats) of the softmax over every class but ``ignore_index``.

    Args:
        logits: (B, C, H, W).
        mask: (B, H, W) bool valid pixels, or None for all.
        ignore_index: the class the network never predicts (0), left out of the softmax.

    Returns:
        Scalar.
    """
    keep = [c for c in range(logits.shape[1]) if c != ignore_index]
    logp = F.log_softmax(logits[:, keep].float(), dim=1)
    ent = -(logp.exp() * logp).sum(1)
    if mask is None:
        return ent.mean()
    return (ent * mask).sum() / mask.sum().clamp_min(1)


# --- the adapter -------------------------------------------------------------------------------


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    # (B, C, h, w) map at flat (B * h * w) indices -> (N, C).
    B, C, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(B * h * w, C)[index]


class Adapter(nn.Module):
    """The adaptation part of a training run (see the module docstring).

    Args:
        cfg: the TrainConfig (or any object with its fields).
        feature_channels: channels of ``features[s]`` per output stride.
        things: thing class ids of the label space.
    """

    def __init__(self, cfg: TrainConfig, feature_channels: dict[int, int], things: Sequence[int]):
        super().__init__()
        if cfg.method not in ADAPT_METHODS:
            raise ConfigError(f"Adapter: method must be one of {ADAPT_METHODS}, got {cfg.method!r}")
        self.cfg = cfg
        self.method = cfg.method
        self.scales = tuple(cfg.ot_scales)
        self.scale_weights = tuple(cfg.ot_scale_weights)
        if len(self.scale_weights) != len(self.scales):
            raise ConfigError("ot_scale_weights needs one weight per entry of ot_scales")
        missing = [s for s in self.scales if s not in feature_channels]
        if missing:
            raise ConfigError(f"the model has no features at strides {missing}")
        self.things = tuple(int(t) for t in things)
        self.imn = IntensityMappingNet(cfg.imn_width) if cfg.imn else None
        # Target batch-norm statistics (target_bn = "domain"); build_adapter sets them, since
        # they follow the model's layers.
        self.target_stats: DomainStatistics | None = None
        self._mapped = None  # (image, mask, mapped image) of the last prepare_target
        self.domain_heads = None
        if self.method == "udabp":
            self.domain_heads = nn.ModuleDict(
                {
                    str(s): _DomainClassifier(feature_channels[s], cfg.udabp_hidden)
                    for s in self.scales
                }
            )

    # -- target input --

    def prepare_target(self, image: torch.Tensor, mask: torch.Tensor | None = None):
        """The target image as the network should see it: I_t->s = I_t + IMN(I_t) with IMN on.

        Args:
            image: (B, 5, H, W) normalised target range image (data.py; 0 at invalid pixels).
            mask: (B, H, W) valid pixels; None infers them as the pixels with a non-zero channel
                (the loader zeroes invalid ones), so IMN never paints the empty pixels.

        Returns:
            (B, 5, H, W), differentiable w.r.t. IMN's parameters; the input itself without IMN.
        """
        if self.imn is None:
            return image
        mapped = self._map_intensity(image, mask)
        # The IMN loss of this step reuses the mapping (the loop passes the same image tensor).
        self._mapped = (image, mask, mapped) if torch.is_grad_enabled() else None
        return mapped

    def _map_intensity(self, image, mask):
        if mask is None:
            mask = (image != 0).any(1)
        intensity = image[:, INTENSITY_CHANNEL : INTENSITY_CHANNEL + 1]
        mapped = intensity + self.imn(intensity) * mask[:, None].to(intensity.dtype)
        return torch.cat(
            [image[:, :INTENSITY_CHANNEL], mapped, image[:, INTENSITY_CHANNEL + 1 :]], 1
        )

    # -- the loss --

    def loss(
        self,
        src_out: dict,
        tgt_out: dict,
        src_batch: dict,
        tgt_batch: dict,
        progress: float,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The weighted adaptation loss of one step.

        Args:
            src_out: the model's outputs on the source batch.
            tgt_out: the model's outputs on ``prepare_target(target image)``.
            src_batch: source batch: image, mask, semantic, instance (ground truth is used).
            tgt_batch: target batch: only image and mask are read.
            progress: fraction of training done, in [0, 1] (curriculum, DANN schedule).

        Returns:
            (loss scalar, logs of floats).
        """
        # never labels: the image, the valid pixels and their points
        tgt_batch = {k: tgt_batch[k] for k in ("image", "mask", "xyz") if k in tgt_batch}
        progress = min(max(float(progress), 0.0), 1.0)
        device = src_out["pre_logits"].device
        loss = torch.zeros((), device=device)
        logs: dict[str, float] = {}
        if self.imn is not None and self.cfg.imn_weight > 0:
            value = self._imn_loss(src_batch, tgt_batch)
            loss = loss + self.cfg.imn_weight * value
            logs["imn"] = float(value.detach())
        if self.method == "adaptlps" and self.cfg.ms_fsot:
            value, parts = self._ms_fsot(src_out, tgt_out, src_batch, tgt_batch, progress)
            loss = loss + self.cfg.ot_weight * value
            logs.update(parts)
        elif self.method == "gca":
            value, parts = self._gca(src_out, tgt_out, src_batch, tgt_batch)
            loss = loss + value
            logs.update(parts)
        elif self.method == "udabp":
            value, parts = self._udabp(src_out, tgt_out, src_batch, tgt_batch, progress)
            loss = loss + self.cfg.udabp_weight * value
            logs.update(parts)
        return loss, logs

    def _imn_loss(self, src_batch, tgt_batch):
        cached, self._mapped = self._mapped, None
        if cached is not None and cached[0] is tgt_batch["image"]:
            mapped = cached[2]
        else:
            mapped = self._map_intensity(tgt_batch["image"], tgt_batch["mask"])
        mask = tgt_batch["mask"]
        tgt_i = mapped[:, INTENSITY_CHANNEL][mask]
        raw_i = tgt_batch["image"][:, INTENSITY_CHANNEL][mask]
        src_i = src_batch["image"][:, INTENSITY_CHANNEL][src_batch["mask"]]
        if src_i.numel() == 0:
            return tgt_i.sum() * 0.0
        goal = histogram_matched(raw_i.float(), src_i.float())
        if self.training:  # the affine part follows the data, as batch norm does
            self.imn.fit_affine(raw_i, goal)
        return _intensity_loss(tgt_i.float(), goal)

    def _target_labels(self, tgt_out, mask, xyz=None):
        # The network's own panoptic predictions (no gradient); semantic-only needs classes only.
        with torch.no_grad():
            logits = tgt_out["semantic_logits"].detach().float()
            if self.cfg.semantic_only:
                logits = logits.clone()
                logits[:, 0] = -torch.inf
                sem = torch.where(mask, logits.argmax(1), 0)
                return sem, torch.zeros_like(sem)
            from adaptlps.train.postprocess import panoptic_from_outputs

            return panoptic_from_outputs(
                logits,
                tgt_out["center"].detach(),
                tgt_out["offset"].detach(),
                self.things,
                mask=mask,
                xyz=xyz,
                threshold=self.cfg.center_threshold,
                nms_kernel=self.cfg.nms_kernel,
                top_k=self.cfg.top_k,
                merge_radius=self.cfg.center_merge_m,
            )

    def _samples(self, sem, inst, valid, size, progress):
        if not self.cfg.ias:
            return random_sample(downsample_valid(valid, size), self.cfg.ot_max_samples)
        s, i, v = downsample_labels(sem, inst, valid, size, self.things)
        fraction = progress if self.cfg.ias_curriculum else 1.0
        return curriculum_sample(
            s,
            i,
            v,
            self.things,
            fraction,
            self.cfg.ias_samples,
            semantic_only=self.cfg.semantic_only,
            max_samples=self.cfg.ot_max_samples,
        )

    def _ms_fsot(self, src_out, tgt_out, src_batch, tgt_batch, progress):
        if self.cfg.ias:
            tgt_sem, tgt_inst = self._target_labels(
                tgt_out, tgt_batch["mask"], tgt_batch.get("xyz")
            )
        else:
            tgt_sem = tgt_inst = torch.zeros_like(tgt_batch["mask"], dtype=torch.long)
        src_sem, src_inst = src_batch["semantic"], src_batch["instance"]
        costs, src_thing, tgt_thing = [], [], []
        logs: dict[str, float] = {}
        for s in self.scales:
            fs, ft = src_out["features"][s], tgt_out["features"][s]
            size = tuple(fs.shape[-2:])
            ps = F.adaptive_avg_pool2d(src_out["pre_logits"], size)
            pt = F.adaptive_avg_pool2d(tgt_out["pre_logits"], tuple(ft.shape[-2:]))
            a = self._samples(src_sem, src_inst, src_batch["mask"], size, progress)
            b = self._samples(tgt_sem, tgt_inst, tgt_batch["mask"], tuple(ft.shape[-2:]), progress)
            costs.append(
                fsot_feature_cost(
                    _gather(fs, a.index),
                    _gather(ft, b.index),
                    _gather(ps, a.index),
                    _gather(pt, b.index),
                )
            )
            src_thing.append(a.is_thing)
            tgt_thing.append(b.is_thing)
            logs[f"ot_n{s}"] = float(a.index.numel() + b.index.numel()) / 2
        masked = self.cfg.ias  # stuff/thing constraint of IAS (paper III-B)
        result = ms_fsot_loss(
            costs,
            self.cfg.ot_reg,
            self.cfg.ot_reg_m,
            self.scale_weights,
            src_thing if masked else None,
            tgt_thing if masked else None,
            max_iter=self.cfg.ot_max_iter,
            tol=self.cfg.ot_tol,
            reg_type=self.cfg.ot_reg_type,
        )
        for k, s in enumerate(self.scales):
            logs[f"ot_s{s}"] = float(result.per_scale[k])
        logs["ot"] = float(result.loss.detach())
        logs["ot_mass"] = float(result.mass.mean())
        if result.info is not None:
            logs["ot_iters"] = float(result.info.iterations)
            logs["ot_float64_retry"] = float(result.info.float64_retry)
        return result.loss, logs

    def _valid_cells(self, mask, size):
        return downsample_valid(mask, size)

    def _gca(self, src_out, tgt_out, src_batch, tgt_batch):
        total = torch.zeros((), device=src_out["pre_logits"].device)
        logs: dict[str, float] = {}
        for s, weight in zip(self.scales, self.scale_weights, strict=True):
            fs, ft = src_out["features"][s], tgt_out["features"][s]
            a = random_sample(
                self._valid_cells(src_batch["mask"], fs.shape[-2:]), self.cfg.gca_samples
            )
            b = random_sample(
                self._valid_cells(tgt_batch["mask"], ft.shape[-2:]), self.cfg.gca_samples
            )
            if a.index.numel() < 2 or b.index.numel() < 2:
                continue
            value = log_euclidean_coral(
                _gather(fs, a.index), _gather(ft, b.index), self.cfg.gca_floor
            )
            total = total + weight * value
            logs[f"gca_s{s}"] = float(value.detach())
        ent = entropy_loss(tgt_out["semantic_logits"], tgt_batch["mask"])
        logs["gca"] = float(total.detach())
        logs["entropy"] = float(ent.detach())
        return self.cfg.gca_weight * total + self.cfg.entropy_weight * ent, logs

    def _udabp(self, src_out, tgt_out, src_batch, tgt_batch, progress):
        lam = dann_lambda(progress) if self.cfg.udabp_warmup else 1.0
        total = torch.zeros((), device=src_out["pre_logits"].device)
        correct = count = 0.0
        for s, weight in zip(self.scales, self.scale_weights, strict=True):
            head = self.domain_heads[str(s)]
            parts = []
            for out, batch, label in ((src_out, src_batch, 0.0), (tgt_out, tgt_batch, 1.0)):
                feat = out["features"][s]
                valid = self._valid_cells(batch["mask"], feat.shape[-2:])
                logits = head(grad_reverse(feat.float(), lam))[valid]
                if logits.numel() == 0:
                    continue
                target = torch.full_like(logits, label)
                parts.append(F.binary_cross_entropy_with_logits(logits, target))
                correct += float(((logits > 0).float() == target).sum())
                count += logits.numel()
            # Mean of the two domains' losses, so batch composition does not weigh them.
            if parts:
                total = total + weight * sum(parts) / len(parts)
        logs = {
            "udabp": float(total.detach()),
            "grl_lambda": lam,
            "domain_acc": correct / max(count, 1.0),
        }
        return total, logs


def build_adapter(
    cfg: TrainConfig, model: nn.Module, device: torch.device | None = None
) -> Adapter | None:
    """The adapter of a run: None for ``source-only`` and ``oracle``.

    Args:
        cfg: the run's TrainConfig.
        model: the PanopticNet (its ``feature_channels`` size the domain classifier; a model
            without that attribute is probed with one small forward pass).
        device: where the adapter goes (default: where it was built, the CPU).

    Returns:
        An Adapter (optimise its parameters with the model's), or None.

    Raises:
        ConfigError: an unknown method, or scales the model does not have.
    """
    if cfg.method in NO_ADAPTER:
        return None
    if cfg.method not in ADAPT_METHODS:
        raise ConfigError(f"unknown method {cfg.method!r}; known: {NO_ADAPTER + ADAPT_METHODS}")
    channels = getattr(model, "feature_channels", None)
    if channels is None:
        channels = _probe_channels(model)
    adapter = Adapter(cfg, dict(channels), label_space(cfg.label_space).things)
    if cfg.target_bn == "domain":
        adapter.target_stats = DomainStatistics(model)
    return adapter.to(device) if device is not None else adapter


def _probe_channels(model: nn.Module) -> dict[int, int]:
    training = model.training
    device = next(model.parameters()).device
    try:
        model.eval()
        with torch.no_grad():
            out = model(torch.zeros(1, 5, 32, 256, device=device))
    finally:
        model.train(training)
    return {s: int(f.shape[1]) for s, f in out["features"].items()}
