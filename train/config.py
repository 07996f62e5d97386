"""The trainer's configuration: every knob on one screen, read from TOML and ``--set`` overrides.

A run is fully described by one frozen ``TrainConfig`` (its ``asdict`` is stored in every
checkpoint). Files are TOML with the same keys, the model's under a ``[model]`` table::

    method = "adaptlps"
    epochs = 30
    [model]
    preset = "gpu"      # or width = 32 ...

Overrides are ``key=value`` strings whose value is parsed as a TOML value (``lr=0.01``,
``ot_scales=[8,16]``, ``imn=false``, ``out_dir=runs/a``; a bare word is a string, and a
comma-separated list is a tuple). Unknown keys and values of the wrong type raise ConfigError
(tables are read by ``adaptlps.shared.config.from_table``).
"""

from __future__ import annotations

import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from adaptlps.shared.config import from_table, read_toml
from adaptlps.shared.errors import ConfigError
from adaptlps.shared.jsonio import to_jsonable
from adaptlps.shared.labels import LABEL_SPACES

# The method registry, in the order the paper's tables list the methods; every other list of
# methods (adapt.py, the benchmark's plan and tables) derives from these.
BASELINE_METHODS = ("gca", "udabp")  # published adaptation baselines, run as published
ADAPT_METHODS = (*BASELINE_METHODS, "adaptlps")  # train with an adapter (adapt.py)
NO_ADAPTER = ("source-only", "oracle")  # the task loss only: the lower and upper bound
METHODS = (NO_ADAPTER[0], *ADAPT_METHODS, NO_ADAPTER[1])
SOURCES = ("auto", "virtual", "source")
OPTIMIZERS = ("sgd", "adam", "adamw")
SCHEDULES = ("step", "cosine")
OT_REG_TYPES = ("entropy", "kl")  # the unbalanced OT entropy's reference measure
OFFSETS = ("metric", "pixel")
CENTER_LOSSES = ("focal", "bce", "mse")
TARGET_BN = ("batch", "mixed", "domain", "source")
SPLITS = ("source_val", "target_val")
METRICS = ("PQ", "SQ", "RQ", "mIoU", "PQ_dagger", "PQ_th", "PQ_st")
# Keys that may differ between a checkpoint and the config resuming it: they change where and how
# fast a run goes, never what it computes.
RESUME_FREE = ("out_dir", "workers", "eval_batch_size", "progress")


@dataclass(frozen=True)
class ModelConfig:
    """The range-image network (see model.py).

    Attributes:
        width: channels of the stem; encoder stage k has ``width * stage_mults[k]``.
        depth: residual blocks per encoder stage.
        decoder_width: channels of the decoder at strides 4-32 (and so of ``features[s]``).
        head_width: channels of the decoder at strides 2 and 1, of ``pre_logits`` and the heads
            (narrower, because full-resolution convolutions dominate the cost).
        stage_mults: width multipliers of the encoder stages at output strides 2..32.
        row_stride_cap: the largest downsampling along the rows (range images are 32-64 rows).
    """

    width: int = 16
    depth: int = 1
    decoder_width: int = 32
    head_width: int = 16
    stage_mults: tuple[int, ...] = (1, 2, 3, 4, 4)
    row_stride_cap: int = 4

    def __post_init__(self):
        if min(self.width, self.depth, self.decoder_width, self.head_width) < 1:
            raise ConfigError(f"model: widths and depth must be >= 1: {self}")
        if len(self.stage_mults) != 5 or min(self.stage_mults) < 1:
            raise ConfigError("model.stage_mults: five positive multipliers (strides 2..32)")
        if self.row_stride_cap not in (1, 2, 4, 8, 16):
            raise ConfigError("model.row_stride_cap must be a power of two <= 16")


# ~0.26 M parameters: trains at 32x1024, batch 4, in about 0.4 s a step on two CPU cores.
CPU_MODEL = ModelConfig()
# ~3 M parameters, for a GPU.
GPU_MODEL = ModelConfig(
    width=32, depth=2, decoder_width=64, head_width=32, stage_mults=(1, 2, 4, 6, 8)
)
MODEL_PRESETS = {"cpu": CPU_MODEL, "gpu": GPU_MODEL}


@dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run.

    Groups: method and its components (used by adapt.py / calibration.py), data, model,
    optimisation, schedule and selection, losses, post-processing, evaluation, runtime.
    ``lr=None`` means the optimiser's default (SGD 0.07, Adam 1e-4, AdamW 2e-3).
    """

    # --- method (DESIGN.md section 7) ---
    method: str = "source-only"
    source: str = "auto"  # what the task loss trains on: auto = virtual if present, else source
    imn: bool = True  # intensity mapping network on the target intensity channel
    ms_fsot: bool = True  # multi-scale feature-space unbalanced OT
    ias: bool = True  # instance-aware sampling for OT
    # recalibrate the first batch norm on target data before evaluating (PDC-Lite); off by default,
    # since target_bn = "source" evaluates with the statistics it trained with (README: Batch norm)
    pdc_lite: bool = False
    calibrate_baselines: bool = False  # also apply PDC-Lite to source-only and oracle
    ot_scales: tuple[int, ...] = (4, 8, 16, 32)
    ot_weight: float = 0.1
    ot_scale_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    ot_reg: float = 0.1  # entropic regularisation of the Sinkhorn iterations
    ot_reg_m: float = 1.0  # marginal relaxation (unbalanced OT)
    # The entropy term's reference: "kl" (a b^T, Chizat et al.; POT's default) or "entropy" (the
    # all-ones matrix). The paper's unbalanced OT destroys the mass of outliers: with "kl" the
    # plan carries less than the marginals whatever the sample count (0.645 at n = 256 and 1024;
    # 0.80 -> 0.78 in a 200-step kitti -> nuscenes run), where "entropy" creates mass, more the
    # more samples (1.09 at 256, 1.25 at 1024, 1.50-1.64 in the benchmark's runs).
    ot_reg_type: str = "kl"
    ot_max_samples: int = 1024  # samples per domain and scale (pairs share it evenly)
    ot_tol: float = 1e-4  # Sinkhorn stopping tolerance on the marginal conditions
    ot_max_iter: int = 1000
    ias_samples: int = 64  # samples per (class, instance) pair
    ias_curriculum: bool = True  # linear schedule from random to instance-aware sampling
    imn_weight: float = 1.0  # 1-D OT loss of mapped target vs source intensities (0: paper's)
    imn_width: int = 16
    imn_lr_scale: float = 10.0  # IMN's learning rate = this x the run's (it starts at identity)
    # How target batches pass the batch norms: "batch" normalises them with their own statistics
    # in training and leaves the running (source) statistics alone, so evaluation normalises
    # target features with source statistics; "mixed" lets them move the running statistics
    # too, which mixes the domains in what evaluation uses; "domain" keeps target running
    # statistics of every layer (calibration.DomainStatistics) that target batches move in
    # training and that evaluation on the target uses: one regime in both; "source" normalises
    # target batches with the running (source) statistics in training, as evaluation does
    # without calibration: one regime in both, the source's.
    target_bn: str = "source"
    # The target batch's backward pass: true, the adaptation losses reach the network through
    # both domains' features (as the paper's); false, the target forward runs without gradient
    # (a cheaper step: no target backward) and they move it through the source features only.
    target_backward: bool = True
    # Target scans per step: 0 takes batch_size of them, one per source scan (the paper's); fewer
    # make the step cheaper (the target forward, backward and OT samples shrink with them).
    target_batch_size: int = 0
    gca_weight: float = 1.0
    gca_samples: int = 2048  # feature samples per domain for the correlation matrices
    gca_floor: float = 1e-4  # eigenvalue floor of the log-Euclidean distance
    entropy_weight: float = 0.1
    udabp_weight: float = 1.0  # DANN's: the domain loss at full weight behind the reversal
    udabp_warmup: bool = True
    udabp_hidden: int = 64  # width of the domain classifier
    udabp_lr_scale: float = 10.0  # the domain classifier's learning rate = this x the run's
    semantic_only: bool = False  # train and evaluate the semantic head only (sem13 comparison)
    # --- data ---
    # Which datasets' stores to use when the shards folder holds several ("" = the only one):
    # virtual stores by their source_dataset/target_dataset attrs, source and target stores by
    # their dataset attr.
    source_dataset: str = ""
    target_dataset: str = ""
    pose_corrected: bool = True  # use the stores whose attrs say pose_corrected == this
    label_space: str = "challenge16"
    batch_size: int = 4
    crop_width: int = 768  # random horizontal crops in training; evaluation uses full width
    flip: bool = True
    # The probability that a labelled training scan's intensity channel is replaced by its mean
    # (0 after normalisation), so the network also learns to segment from geometry alone:
    # intensity is the channel that transfers worst between sensors (each answers a material
    # with its own value, which no per-sensor mapping such as IMN undoes). 0: never. On the
    # demo pair at the demo's budget (2 cores): source-only target PQ 6.9 -> 20.2, PQ_th
    # 2.3 -> 11.1 at 0.5 (seed 1: 7.1 -> 24.1, 3.0 -> 14.1); AdaptLPS fine-tuned from the
    # seed-0 model in the source batch-norm regime reaches 25.1 / 14.8 with it and 25.4 / 15.4
    # without (README, "Intensity"), so it is off by default: for a model that meets the
    # target unadapted.
    intensity_dropout: float = 0.0
    center_sigma: float = 2.0  # pixels, of the Gaussian centre heatmap targets
    # > 0: each instance's sigma = max(center_sigma, this x sqrt(its pixels)), so a near object
    # gets a peak as wide as it is; 0: center_sigma for all. 0.15 on the demo pair's oracle
    # (800 SGD steps): PQ_th 14.8 -> 16.8 (seed 0) and 12.9 -> 14.6 (seed 1).
    center_sigma_scale: float = 0.15
    # Instance offsets: "metric" = 3D offsets to the instance's mean point in metres (one scale
    # for an object near or far); "pixel" = (row, col) offsets in pixels (Panoptic-DeepLab).
    offsets: str = "metric"
    # --- model ---
    model: ModelConfig = field(default_factory=ModelConfig)
    # --- optimisation ---
    optimizer: str = "sgd"
    lr: float | None = None
    momentum: float = 0.9
    weight_decay: float = 1e-4
    # "step": SGD x lr_gamma at lr_milestones, Adam x adam_epoch_decay per epoch; "cosine": from
    # the base lr to lr_final x base lr along half a cosine over the run (any optimiser).
    lr_schedule: str = "step"
    lr_milestones: tuple[float, ...] = (0.6, 0.85)  # SGD: x lr_gamma at these fractions of steps
    lr_gamma: float = 0.1
    adam_epoch_decay: float = 0.99  # Adam: lr x this after each epoch
    lr_final: float = 0.01
    warmup_steps: int = 0
    grad_clip: float = 10.0  # max gradient norm; 0 = off
    # --- schedule and model selection ---
    epochs: int = 50
    steps: int = 0  # 0 = epochs x steps_per_epoch
    steps_per_epoch: int = 0  # 0 = one pass over the training store
    eval_every: int = 1  # epochs
    # Steps per point of the training curve that every epoch's record keeps (``train_curve``: the
    # mean of each logged term over those steps), so that a one-epoch fine-tuning run still shows
    # whether its losses fell; 0 = a tenth of an epoch.
    curve_every: int = 0
    patience: int = 5  # evaluations without improvement before stopping; 0 = never stop
    select_metric: str = "auto"  # "split/metric"; auto = source_val/PQ (oracle: target_val/PQ)
    select_on_target_labels: bool = False  # allow target_val selection (leaks target labels)
    # Evaluate the target's validation scans after each epoch too: the target's curve in the
    # log (no selection reads it, but the oracle's). false: the source's only, as `make demo`
    # does (its target numbers come from adaptlps-eval at the end).
    val_target: bool = True
    # --- losses ---
    lovasz_weight: float = 1.0
    # "focal": the penalty-reduced focal loss of CenterNet on the Gaussian targets (confident
    # peaks); "bce": binary cross-entropy on them; "mse": Panoptic-DeepLab's squared error x 200.
    center_loss: str = "focal"
    # 0.2: on the demo pair's oracle (800 SGD steps) the focal term at weight 1 took the shared
    # trunk from the semantics (mIoU 45 -> 52.5, PQ_th 11.9 -> 14.8 at 0.2; see
    # benchmarks/bench_panoptic_parts.py), while its peaks stayed confident (bce's did not)
    center_weight: float = 0.2
    offset_weight: float = 1.0  # per metre (metric offsets) or per pixel (pixel offsets: 0.1)
    class_weight_power: float = 0.5  # class weights = (frequency + 1e-3) ** -power
    # --- post-processing and evaluation ---
    center_threshold: float = 0.1
    nms_kernel: int = 5
    # Metric offsets: drop a centre whose voted 3D position lies within this many metres of a
    # better one's (one near object carries several peaks); 0 = off. Chosen on the oracle of the
    # demo pair: PQ_th 8.0 -> 11.9 at 1 m (same checkpoint), while ground-truth centres and
    # offsets still score PQ_th 99.8 (2 m: 99.1, it starts merging neighbours).
    center_merge_m: float = 1.0
    # RangeNet++'s kNN refinement of the semantic labels before the grouping (its defaults: k 5
    # in a 5 x 5 window, 1 m cutoff; postprocess.knn_refine) in every evaluation; 0 = off. The
    # target pseudo-labels of instance-aware sampling take the plain argmax. Chosen on the source
    # side: on their virtual validation scans the benchmark's six first-seed source-only and
    # AdaptLPS models (trained without it) gain 0.3-2.0 PQ. On the target, the oracles: nuscenes
    # PQ 48.4 -> 51.6 (PQ_th 32.9 -> 36.9), pandaset 40.8 -> 41.8.
    knn: int = 5
    knn_window: int = 5
    knn_cutoff_m: float = 1.0
    top_k: int = 100
    eval_min_points: int = 15  # nuScenes convention (SemanticKITTI: 50)
    eval_on_points: bool = True  # evaluate on every 3D point where the store keeps them
    eval_batch_size: int = 4
    # --- runtime ---
    seed: int = 0
    workers: int = 2
    amp: bool = True  # bfloat16 autocast on CUDA (ignored on CPU)
    # NHWC convolutions: on 2 CPU cores evaluation 18 -> 29 scans/s, a training step -3%
    # (benchmarks/bench_train.py --cpu-options; CPU bf16 autocast was 6x slower there)
    channels_last: bool = True
    device: str = "auto"  # auto, cpu, cuda
    progress: bool = True
    out_dir: str = "runs/default"
    # A checkpoint whose model weights and data statistics start a fresh run (the optimiser
    # starts anew): adaptation fine-tunes a source-only model, as the paper does (IV-B).
    init_from: str = ""

    def __post_init__(self):
        _check_choice("method", self.method, METHODS)
        _check_choice("source", self.source, SOURCES)
        _check_choice("optimizer", self.optimizer, OPTIMIZERS)
        _check_choice("target_bn", self.target_bn, TARGET_BN)
        _check_choice("lr_schedule", self.lr_schedule, SCHEDULES)
        _check_choice("ot_reg_type", self.ot_reg_type, OT_REG_TYPES)
        _check_choice("offsets", self.offsets, OFFSETS)
        _check_choice("center_loss", self.center_loss, CENTER_LOSSES)
        for name in ("imn_lr_scale", "udabp_lr_scale"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        _check_choice("label_space", self.label_space, tuple(LABEL_SPACES))
        if not set(self.ot_scales) <= {4, 8, 16, 32} or not self.ot_scales:
            raise ConfigError(
                f"ot_scales must be a non-empty subset of (4, 8, 16, 32): {self.ot_scales}"
            )
        if len(self.ot_scale_weights) != len(self.ot_scales):
            raise ConfigError("ot_scale_weights needs one weight per entry of ot_scales")
        for name in ("batch_size", "crop_width", "epochs", "eval_every", "ias_samples", "top_k"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "steps",
            "steps_per_epoch",
            "patience",
            "warmup_steps",
            "workers",
            "curve_every",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.target_batch_size <= self.batch_size:
            raise ConfigError(
                f"target_batch_size must be in 0..batch_size ({self.batch_size}; 0 = batch_size), "
                f"got {self.target_batch_size}"
            )
        if self.nms_kernel < 1 or self.nms_kernel % 2 == 0:
            raise ConfigError(f"nms_kernel must be odd and positive, got {self.nms_kernel}")
        if not 0 <= self.intensity_dropout <= 1:
            raise ConfigError(f"intensity_dropout must be in [0, 1], got {self.intensity_dropout}")
        if self.center_sigma_scale < 0:
            raise ConfigError(f"center_sigma_scale must be >= 0, got {self.center_sigma_scale}")
        if self.knn < 0 or self.knn_window < 1 or self.knn_window % 2 == 0:
            raise ConfigError(
                f"knn must be >= 0 and knn_window odd and positive, got {self.knn}, "
                f"{self.knn_window}"
            )
        if self.knn_cutoff_m <= 0:
            raise ConfigError(f"knn_cutoff_m must be positive, got {self.knn_cutoff_m}")
        if self.center_merge_m < 0:
            raise ConfigError(f"center_merge_m must be >= 0, got {self.center_merge_m}")
        if self.lr is not None and self.lr <= 0:
            raise ConfigError(f"lr must be positive, got {self.lr}")
        if list(self.lr_milestones) != sorted(self.lr_milestones):
            raise ConfigError("lr_milestones must be increasing fractions of the run")
        if self.target_bn == "source" and self.calibrates:
            raise ConfigError(
                'target_bn = "source" trains on target features normalised with the source '
                "statistics, which PDC-Lite would replace at evaluation: set pdc_lite = false"
            )
        if not self.target_backward and self.imn and self.imn_weight == 0 and self.adapts:
            raise ConfigError(
                "imn_weight = 0 trains IMN through the network's losses only, which needs the "
                "target backward pass: set target_backward = true or imn_weight > 0"
            )
        split, metric = self.selection
        if split == "target_val" and not self.val_target:
            raise ConfigError(
                f"select_metric={self.select_metric!r} ({self.method}) selects on the target's "
                "validation scans, which val_target = false leaves out"
            )
        if split == "target_val" and self.method != "oracle" and not self.select_on_target_labels:
            raise ConfigError(
                f"select_metric={self.select_metric!r} selects the model on target labels, which "
                "leaks them into an unsupervised method; set select_on_target_labels=true to "
                "allow it"
            )

    @property
    def selection(self) -> tuple[str, str]:
        """(split, metric) of model selection and early stopping, ``auto`` resolved."""
        if self.select_metric == "auto":
            return ("target_val" if self.method == "oracle" else "source_val"), "PQ"
        split, _, metric = self.select_metric.partition("/")
        if split not in SPLITS or metric not in METRICS:
            raise ConfigError(
                f"select_metric must be 'auto' or one of {SPLITS} / {METRICS} "
                "(e.g. 'source_val/PQ'),"
                f" got {self.select_metric!r}"
            )
        return split, metric

    @property
    def base_lr(self) -> float:
        """The learning rate at the start of the run."""
        if self.lr is not None:
            return self.lr
        return 0.07 if self.optimizer == "sgd" else 1e-4 if self.optimizer == "adam" else 2e-3

    @property
    def adapts(self) -> bool:
        """True for the methods that train with an adapter (adapt.py)."""
        return self.method in ADAPT_METHODS

    @property
    def calibrates(self) -> bool:
        """True when the target is evaluated after PDC-Lite."""
        return self.pdc_lite and (self.adapts or self.calibrate_baselines)

    # --- reading and writing ---

    @classmethod
    def from_dict(cls, data: dict, where: str = "config") -> TrainConfig:
        """Build a config from a (TOML or checkpoint) dict; ``model`` may be a table or preset."""
        return _build(cls, data, where)

    @classmethod
    def load(
        cls, path: str | Path | None = None, overrides: typing.Sequence[str] = ()
    ) -> TrainConfig:
        """Read a TOML file (or the defaults) and apply ``key=value`` overrides.

        Raises:
            ConfigError: unreadable TOML, unknown keys, values of the wrong type.
        """
        data = read_toml(path) if path is not None else {}
        cfg = cls.from_dict(data, where=str(path or "config"))
        return apply_overrides(cfg, overrides)

    def to_dict(self) -> dict:
        """Plain JSON-able dict (tuples as lists), the form stored in checkpoints."""
        return to_jsonable(self)


def apply_overrides(cfg: TrainConfig, overrides: typing.Sequence[str]) -> TrainConfig:
    """Apply ``key=value`` strings (``model.width=32``) to a config, parsing typed values.

    Raises:
        ConfigError: a string without ``=``, an unknown key or a value of the wrong type.
    """
    data = cfg.to_dict()
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        value = _parse_value(text.strip())
        if key == "model" or key.startswith("model."):
            sub = key.partition(".")[2]
            if not sub:
                data["model"] = value
                continue
            if not isinstance(data["model"], dict):
                data["model"] = to_jsonable(_model_from(data["model"], "--set: "))
            data["model"] = {**data["model"], sub: value}
        else:
            data[key] = value
    return TrainConfig.from_dict(data, where="--set")


def model_named(path: str | Path | None, overrides: typing.Sequence[str]) -> bool:
    """Whether a config file or an override sets the model (else the device picks a preset)."""
    if any(o.partition("=")[0].strip().partition(".")[0] == "model" for o in overrides):
        return True
    if path is None:
        return False
    try:
        return "model" in tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return False  # TrainConfig.load has already reported a bad file


def _parse_value(text: str):
    # TOML gives typed scalars and arrays; a bare word is a string, "4,8,16" a list.
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    if "," in text:
        return [_parse_value(part.strip()) for part in text.split(",") if part.strip()]
    return text


def _check_choice(name: str, value, choices: tuple) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {list(choices)}, got {value!r}")


def _model_from(value, prefix: str) -> ModelConfig:
    # ``model`` is a preset name, or a table of ModelConfig keys on top of a preset ("preset",
    # default "cpu"); ``prefix`` starts the messages ("run.toml: ").
    if isinstance(value, ModelConfig):
        return value
    if isinstance(value, str):
        if value not in MODEL_PRESETS:
            raise ConfigError(
                f"{prefix}unknown model preset {value!r}; known: {sorted(MODEL_PRESETS)}"
            )
        return MODEL_PRESETS[value]
    if isinstance(value, dict):
        value = dict(value)
        base = _model_from(value.pop("preset", "cpu"), prefix)
        return from_table(
            ModelConfig,
            value,
            where="model",
            file=prefix.removesuffix(": ") or None,
            base=base,
            from_cli=True,
        )
    raise ConfigError(f"{prefix}model must be a preset name or a table, got {type(value).__name__}")


def _build(cls, data: dict, where: str):
    # The command line's strings (``--set imn=off``, ``lr=none``) are taken in files too.
    return from_table(cls, data, file=where, convert={"model": _model_from}, from_cli=True)
