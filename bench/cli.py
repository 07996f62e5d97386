"""``adaptlps-benchmark``: run the paper's experiments on synthetic pairs and write the report."""

from __future__ import annotations

from pathlib import Path

import click

from adaptlps.shared.errors import AdaptLPSError


def _plan(config: str, quick: bool):
    from adaptlps.bench.plan import load_benchmark, make_plan

    return make_plan(load_benchmark(config, quick=quick))


_config = click.option(
    "--config",
    default="pipelines.toml",
    show_default=True,
    type=click.Path(dir_okay=False),
    help="The pipelines.toml whose [benchmark] table sets pairs and scale.",
)
_quick = click.option("--quick", is_flag=True, help="The quick variant ([benchmark.quick]).")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """The paper's tables on synthetic domain pairs (make benchmark)."""


@main.command("plan")
@_config
@_quick
def plan_cmd(config: str, quick: bool) -> None:
    """List the runs and evaluations, without running anything."""
    try:
        plan = _plan(config, quick)
    except AdaptLPSError as err:
        raise click.ClickException(str(err)) from None
    steps = 0
    for run in plan.runs:
        steps += run.settings["steps"]
        start = f" <- {run.init_from}" if run.init_from else ""
        evals = ", ".join(f"{e.name}[{e.calibration}]" for e in run.evals)
        click.echo(
            f"{run.name:48s} {run.method:12s} {run.settings['steps']:5d} steps{start}; {evals}"
        )
    click.echo(f"{len(plan.runs)} runs, {steps} steps; results in {plan.config.runs_dir}")


@main.command("run")
@_config
@_quick
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--no-figures", is_flag=True, help="Tables only.")
def run_cmd(config: str, quick: bool, workers: int, no_figures: bool) -> None:
    """Generate, preprocess, train, evaluate, measure; then write the report."""
    from adaptlps.bench.report import write_report
    from adaptlps.bench.runner import Runner

    try:
        plan = _plan(config, quick)
        runner = Runner(plan, Path(config).resolve().parent, log=click.echo, workers=workers)
        failed = runner.all()
        path = write_report(plan, runner.shards, with_figures=not no_figures)
    except AdaptLPSError as err:
        raise click.ClickException(str(err)) from None
    click.echo(f"wrote {path}")
    if failed:
        raise click.ClickException(
            f"{len(failed)} run(s) failed (listed in the report): {', '.join(failed)}"
        )


@main.command("report")
@_config
@_quick
@click.option("--no-figures", is_flag=True, help="Tables only.")
def report_cmd(config: str, quick: bool, no_figures: bool) -> None:
    """Rewrite the report from what a (possibly partial) run left."""
    from adaptlps.bench.report import write_report
    from adaptlps.preprocess.config import load_config

    try:
        plan = _plan(config, quick)
        shards = load_config(config).run.shards_dir
        path = write_report(plan, shards, with_figures=not no_figures, command="report")
    except AdaptLPSError as err:
        raise click.ClickException(str(err)) from None
    click.echo(f"wrote {path}")


if __name__ == "__main__":
    main()
