"""The pipeline's commands of ``adaptlps-preprocess``.

virtual-scans, shards, preview, fidelity, clean-cache (and ``run NAME``, a hidden deprecated
alias of ``virtual-scans --pair NAME``). Every one reads ``pipelines.toml`` (``--config``); its
warnings (deprecated keys) print as ``warning: ...`` lines on stderr, and errors of the project's
own types as one line, exiting with status 1. ``--json PATH`` (``-``: stdout) follows the
convention of ``adaptlps.shared.jsonio``.
"""

from __future__ import annotations

import functools
import time
import warnings
from pathlib import Path

import click

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.shared.jsonio import json_option, to_stdout, write_json


def load_config_reporting(config_path):
    """``load_config``, its warnings (deprecated keys) echoed to stderr as ``warning:`` lines."""
    from adaptlps.preprocess.config import load_config

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg = load_config(config_path)
    for message in dict.fromkeys(str(w.message) for w in caught):
        click.echo(f"warning: {message}", err=True)
    return cfg


def _common(f):
    """Options every pipeline command takes."""

    @click.option(
        "--config",
        "config_path",
        type=click.Path(dir_okay=False),
        default=None,
        help="pipelines.toml (default: ./pipelines.toml).",
    )
    @click.option(
        "--workers",
        type=click.IntRange(min=1),
        default=None,
        help="Local worker processes (default: [run] workers; 1 = in this process).",
    )
    @click.option(
        "--scheduler",
        default=None,
        help="A Dask scheduler address (tcp://host:8786): run on that cluster.",
    )
    @click.option(
        "--cache-dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Override [run] cache_dir.",
    )
    @click.option(
        "--shards-dir",
        type=click.Path(file_okay=False),
        default=None,
        help="Override [run] shards_dir.",
    )
    @click.option("--no-progress", is_flag=True, help="No progress bars.")
    @functools.wraps(f)
    def wrapper(config_path, workers, scheduler, cache_dir, shards_dir, no_progress, **kwargs):
        try:
            cfg = load_config_reporting(config_path)
            changes = {}
            if workers is not None:
                changes["workers"] = workers
            if cache_dir is not None:
                changes["cache_dir"] = Path(cache_dir).resolve()
            if shards_dir is not None:
                changes["shards_dir"] = Path(shards_dir).resolve()
            if changes:
                cfg = cfg.with_run(**changes)
            return f(cfg=cfg, scheduler=scheduler, progress=not no_progress, **kwargs)
        except AdaptLPSError as e:
            raise click.ClickException(str(e)) from None

    return wrapper


def _pipeline(cfg, scheduler, progress):
    from adaptlps.preprocess.executor import make_executor
    from adaptlps.preprocess.runner import Pipeline

    ctx = make_executor(cfg.run.workers, scheduler)
    return ctx, lambda ex: Pipeline(cfg, ex, progress)


def _resolve_pair(cfg, pair_name, src, tgt):
    if src or tgt:
        if not (src and tgt):
            raise click.UsageError("give both --src and --tgt (or neither, for the default pair)")
        return cfg.pair_for(src, tgt)
    return cfg.pair(pair_name)


def _summary(report, seconds: float) -> str:
    lines = [f"done in {seconds:.1f} s"]
    for stage in report.computed:
        lines.append(
            f"  {stage:24s} {report.computed[stage]:5d} task(s) run, "
            f"{report.skipped.get(stage, 0):4d} output(s) cached, "
            f"{report.seconds.get(stage, 0):7.1f} s, "
            f"{report.cpu_seconds.get(stage, 0):7.1f} CPU-s"
        )
    if report.mounting:
        m = report.mounting
        lines.append(
            f"  target mounting (estimated): height {m['height_m']:.3f} m, "
            f"roll {m['roll_deg']:.2f} deg, pitch {m['pitch_deg']:.2f} deg, "
            f"from {m['n_scans']} scans"
        )
    for out in report.outputs:
        lines.append(f"  -> {out}")
    return "\n".join(lines)


@click.command("virtual-scans")
@click.option("--src", default=None, help="Source dataset (a [datasets] entry).")
@click.option("--tgt", default=None, help="Target dataset.")
@click.option("--pair", "pair_name", default=None, help="A [pairs] entry (default: default_pair).")
@_common
def virtual_scans_cmd(cfg, scheduler, progress, src, tgt, pair_name):
    """Virtual scans of SRC rendered as TGT's sensor, and the virtual, target and source shards."""
    pair = _resolve_pair(cfg, pair_name, src, tgt)
    ctx, make = _pipeline(cfg, scheduler, progress)
    t = time.perf_counter()
    with ctx as ex:
        report = make(ex).virtual_scans(pair)
    click.echo(f"{pair.source} -> {pair.target}: " + _summary(report, time.perf_counter() - t))


@click.command("run", hidden=True, deprecated="Use 'virtual-scans --pair NAME'.")
@click.argument("name", required=False)
@_common
def run_cmd(cfg, scheduler, progress, name):
    """Deprecated alias of ``virtual-scans --pair NAME`` (default: default_pair)."""
    pair = cfg.pair(name)
    ctx, make = _pipeline(cfg, scheduler, progress)
    t = time.perf_counter()
    with ctx as ex:
        report = make(ex).virtual_scans(pair)
    click.echo(
        f"{pair.name} ({pair.source} -> {pair.target}): "
        + _summary(report, time.perf_counter() - t)
    )


@click.command("shards")
@click.option(
    "--dataset",
    "dataset",
    default=None,
    help="A [datasets] entry (default: the default pair's target).",
)
@click.option(
    "--role", type=click.Choice(["target", "source", "both"]), default="both", show_default=True
)
@_common
def shards_cmd(cfg, scheduler, progress, dataset, role):
    """Target and/or source shard stores of one dataset (pose correction included)."""
    name = dataset or cfg.pair().target
    roles = ("target", "source") if role == "both" else (role,)
    ctx, make = _pipeline(cfg, scheduler, progress)
    t = time.perf_counter()
    with ctx as ex:
        report = make(ex).dataset_shards(name, roles)
    click.echo(f"{name}: " + _summary(report, time.perf_counter() - t))


@click.command("preview")
@click.option("--src", default=None)
@click.option("--tgt", default=None)
@click.option("--pair", "pair_name", default=None)
@click.option("--sequence", default=None, help="Source sequence (default: the first).")
@click.option(
    "--frame", "frames", type=int, multiple=True, help="Frame index (repeatable; default 0)."
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="reports/preview",
    show_default=True,
)
@_common
def preview_cmd(cfg, scheduler, progress, src, tgt, pair_name, sequence, frames, out_dir):
    """PNGs: source, virtual, real target (and ground-truth) range images; a map tile from above."""
    from adaptlps.preprocess.preview import preview_pair

    pair = _resolve_pair(cfg, pair_name, src, tgt)
    ctx, make = _pipeline(cfg, scheduler, progress)
    with ctx as ex:
        paths = preview_pair(make(ex), pair, list(frames) or [0], Path(out_dir), sequence)
    for p in paths:
        click.echo(str(p))


@click.command("fidelity")
@click.option("--src", default=None)
@click.option("--tgt", default=None)
@click.option("--pair", "pair_name", default=None)
@click.option(
    "--kind", type=click.Choice(["ideal", "recorded"]), default="ideal", show_default=True
)
@click.option(
    "--max-scans", type=click.IntRange(min=1), default=None, help="At most N scans per sequence."
)
@json_option(
    "Also write the metrics as JSON to PATH ('-' or no PATH: stdout, instead of the tables)."
)
@_common
def fidelity_cmd(cfg, scheduler, progress, src, tgt, pair_name, kind, max_scans, json_path):
    """Virtual scans vs the synthetic world's true target scans, and naive re-projection."""
    from adaptlps.preprocess import fidelity

    pair = _resolve_pair(cfg, pair_name, src, tgt)
    ctx, make = _pipeline(cfg, scheduler, progress)
    with ctx as ex:
        result = fidelity.evaluate_pair(make(ex), pair, kind, max_scans)
    if json_path:
        # strict=False: NaN stays NaN, as the report (adaptlps.bench.report) reads it.
        write_json(json_path, result, strict=False)
    if to_stdout(json_path):  # stdout carries the JSON alone
        return
    click.echo(
        f"{pair.source} -> {pair.target} against the {kind} {result['gt_sensor']} scans "
        f"({result['virtual']['scans']} scans):"
    )
    click.echo(fidelity.format_table({"virtual": result["virtual"], "naive": result["naive"]}))
    click.echo(fidelity.format_fov_line(result))
    for other, rows in result["against"].items():
        if other != kind:
            click.echo(f"against the {other} scans:")
            click.echo(fidelity.format_table(rows))
    click.echo("on the pixels both return (their common support; hit_iou is 1 by construction):")
    click.echo(
        fidelity.format_table(
            {"virtual": result["virtual_common"], "naive": result["naive_common"]}
        )
    )


@click.command("clean-cache")
@click.option(
    "--dataset", "datasets", multiple=True, help="Only this dataset's outputs (repeatable)."
)
@click.option(
    "--temporaries", is_flag=True, help="Only leftovers of killed runs and unmerged parts."
)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None)
@click.option("--cache-dir", type=click.Path(file_okay=False), default=None)
def clean_cache_cmd(datasets, temporaries, config_path, cache_dir):
    """Delete cached stage outputs (all, a dataset's, or only leftovers of killed runs)."""
    from adaptlps.preprocess.cache import clean

    try:
        root = Path(cache_dir) if cache_dir else load_config_reporting(config_path).run.cache_dir
    except AdaptLPSError as e:
        raise click.ClickException(str(e)) from None
    removed = clean(root, list(datasets) or None, temporaries)
    click.echo(f"removed {len(removed)} path(s) under {root}")


COMMANDS = (virtual_scans_cmd, run_cmd, shards_cmd, preview_cmd, fidelity_cmd, clean_cache_cmd)
