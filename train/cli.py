"""``adaptlps-train`` and ``adaptlps-eval``.

Several processes: ``torchrun --nproc-per-node N -m adaptlps.train.cli SHARDS_DIR ...`` (gloo
on CPU, NCCL on GPUs).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import click

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.shared.jsonio import json_option, to_stdout, write_json
from adaptlps.shared.labels import label_space
from adaptlps.train.config import (
    METHODS,
    MODEL_PRESETS,
    TrainConfig,
    apply_overrides,
    model_named,
)


def _fail(err: AdaptLPSError) -> None:
    click.echo(f"error: {err}", err=True)
    sys.exit(1)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("shards_dir", type=click.Path(path_type=Path))
@click.option(
    "--method", type=click.Choice(METHODS), default=None, help="Overrides the config's method."
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path),
    default=None,
    help="TOML config file.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config key (repeatable).",
)
@click.option("--resume", is_flag=True, help="Continue the run in out_dir/last.pt.")
@click.option("--stop-at-step", type=int, default=None, help="Stop (resumably) after this step.")
def train_main(shards_dir, method, config_file, overrides, resume, stop_at_step):
    """Train a LiDAR panoptic model on the shard stores in SHARDS_DIR."""
    from adaptlps.train.loop import train

    try:
        cfg = TrainConfig.load(config_file, overrides)
        if method is not None:
            cfg = apply_overrides(cfg, [f"method={method}"])
        cfg = _device_preset(cfg, config_file, overrides)
        result = train(cfg, shards_dir, resume=resume, stop_at_step=stop_at_step)
    except AdaptLPSError as err:
        _fail(err)
    if result.history:
        click.echo(
            f"{cfg.method}: {result.step} steps, {result.epoch} epochs"
            f"{' (early stop)' if result.stopped_early else ''}; best {cfg.selection[0]}/"
            f"{cfg.selection[1]} {result.best_value:.4f} at epoch {result.best_epoch}; "
            f"checkpoints in {result.out_dir}"
        )
    if result.learning:
        from adaptlps.train.diagnostics import format_report

        click.echo(f"{cfg.method}: what the run learned\n{format_report(result.learning)}")


def _device_preset(cfg: TrainConfig, config_file, overrides) -> TrainConfig:
    # On CUDA the GPU model preset, unless the config or an override names the model.
    if model_named(config_file, overrides) or cfg.device == "cpu":
        return cfg
    import torch

    if not torch.cuda.is_available():
        return cfg
    click.echo("adaptlps-train: CUDA found, using the gpu model preset (set model=cpu to keep it)")
    return dataclasses.replace(cfg, model=MODEL_PRESETS["gpu"])


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("shards_dir", type=click.Path(path_type=Path))
@json_option(
    "Write the metrics as JSON to PATH ('-' or no PATH: stdout, instead of the table; default:"
    " eval-ROLE-SPLIT.json next to the checkpoint)."
)
@click.option("--split", default="val", show_default=True, help="Target split to evaluate.")
@click.option(
    "--pdc-lite", "calibration", flag_value="pdc-lite", help="Recalibrate the first batch norm."
)
@click.option("--pdc", "calibration", flag_value="pdc", help="Recalibrate every batch norm (PDC).")
@click.option("--no-calibration", "calibration", flag_value="none", help="Evaluate as trained.")
@click.option(
    "--calibration",
    "calibration",
    default="auto",
    show_default=True,
    type=click.Choice(["auto", "none", "pdc-lite", "pdc"]),
    help="auto: as the run did.",
)
@click.option("--workers", type=int, default=None, help="Loader processes.")
@click.option(
    "--dataset", default=None, help="Evaluate on this dataset's stores (default: the run's)."
)
@click.option(
    "--role",
    default="target",
    show_default=True,
    type=click.Choice(["target", "source", "virtual"]),
    help="Which stores: the dataset's scans as target, as source (in-domain tests), or the "
    "run's virtual scans.",
)
@click.option(
    "--set",
    "settings",
    multiple=True,
    metavar="KEY=VALUE",
    help="A post-processing or evaluation setting in place of the run's (e.g. knn=0).",
)
def eval_main(
    checkpoint, shards_dir, json_path, split, calibration, workers, dataset, role, settings
):
    """Evaluate CHECKPOINT on the target stores in SHARDS_DIR; print the PQ table."""
    from adaptlps.train.evaluate import evaluate_checkpoint

    try:
        result = evaluate_checkpoint(
            checkpoint,
            shards_dir,
            split,
            calibration,
            workers,
            dataset=dataset,
            role=role,
            settings=settings,
        )
        space = label_space(result["label_space"])
    except AdaptLPSError as err:
        _fail(err)
    if to_stdout(json_path):  # stdout carries the JSON alone
        write_json(json_path, result)
        return
    click.echo(format_table(result["metrics"], space.things))
    click.echo(
        f"{result['dataset']} {role}/{split}, calibration {result['calibration']}, "
        f"{result['metrics']['scans']} scans"
    )
    written = write_json(
        json_path or Path(checkpoint).with_name(f"eval-{role}-{split}.json"), result
    )
    click.echo(f"wrote {written}")


def format_table(metrics: dict, things: tuple[int, ...] = ()) -> str:
    """The PQ table: overall, things, stuff, then one row per class (values in %)."""

    def pct(v):
        return (
            "   n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.1f}"
        )

    lines = [
        f"{'':22s} {'PQ':>6s} {'SQ':>6s} {'RQ':>6s} {'IoU':>6s} {'TP':>6s} {'FP':>6s} {'FN':>6s}"
    ]
    for name, suffix, iou in (
        ("all", "", "mIoU"),
        ("things", "_th", None),
        ("stuff", "_st", "mIoU_st"),
    ):
        lines.append(
            f"{name:22s} {pct(metrics['PQ' + suffix])} {pct(metrics['SQ' + suffix])} "
            f"{pct(metrics['RQ' + suffix])} {pct(metrics[iou]) if iou else '      '}"
        )
    lines.append(f"{'PQ-dagger':22s} {pct(metrics['PQ_dagger'])}")
    lines.append("-" * len(lines[0]))
    for k, (name, c) in enumerate(metrics["classes"].items()):
        kind = "th" if (k + 1) in things else "st"
        lines.append(
            f"{name[:19]:19s} {kind} {pct(c['PQ'])} {pct(c['SQ'])} {pct(c['RQ'])} {pct(c['IoU'])} "
            f"{c['TP']:6d} {c['FP']:6d} {c['FN']:6d}"
        )
    errors = [
        (name, _top(c.get("FP_on")), _top(c.get("FN_as")))
        for name, c in metrics["classes"].items()
        if c.get("FP_on") or c.get("FN_as")
    ]
    if errors:
        width = max(len(fp) for _, fp, _ in errors)
        lines.append("-" * len(lines[0]))
        lines.append("where the errors lie (the first three): each FP on the true class under most")
        lines.append("of it, each FN as the predicted class over most of it (ignore: as nothing)")
        lines += [f"{name[:19]:19s} FP on {fp:{width}s}  FN as {fn}" for name, fp, fn in errors]
    return "\n".join(lines)


def _top(counts: dict | None, k: int = 3) -> str:
    return ", ".join(f"{name[:10]} {n}" for name, n in list((counts or {}).items())[:k]) or "-"


if __name__ == "__main__":
    train_main()
