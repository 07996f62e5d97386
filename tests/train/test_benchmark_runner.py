"""The benchmark's runner and report end to end on tiny synthetic shard stores."""

import importlib.util
import json
import subprocess
from pathlib import Path

import pytest

from adaptlps.bench.plan import COMPARED, BenchmarkConfig, Pair, make_plan
from adaptlps.bench.report import _figures, _result_stamps, write_report
from adaptlps.bench.runner import Runner, kept_checkpoints
from adaptlps.bench.tables import file_lookup


def _tiny_plan(tmp_path, write_store):
    shards = tmp_path / "shards"
    pair = ("synth-src", "synth-tgt")
    for role, split, n, seed, h in (
        ("virtual", "train", 4, 1, 32),
        ("virtual", "val", 2, 2, 32),
        ("target", "train", 4, 3, 32),
        ("target", "val", 2, 4, 32),
        ("source", "train", 4, 5, 64),
        ("source", "val", 2, 6, 64),
    ):
        write_store(shards / f"{role}-{split}.zarr", role, split, n, seed=seed, H=h, datasets=pair)
    p = Pair("synth", *pair)
    cfg = BenchmarkConfig(
        pairs=(p,),
        main_pair=p,
        semantic_pair=None,
        seeds=(0,),
        source_steps=2,
        adapt_steps=1,
        steps_per_epoch=1,
        ablation=False,
        runs_dir=tmp_path / "runs",
        report=tmp_path / "reports" / "bench.md",
        train={
            "model.width": 8,
            "model.decoder_width": 16,
            "model.head_width": 8,
            "batch_size": 2,
            "crop_width": 128,
            "workers": 0,
            "eval_batch_size": 2,
            "optimizer": "adam",
            "lr": 1e-3,
        },
    )
    return make_plan(cfg), shards


def test_source_only_adaptlps_and_oracle_runs_make_table_2(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    cfg = plan.config
    runs = [
        plan.run("synth/source-only/s0"),
        plan.run("synth/adaptlps/s0"),
        plan.run("synth-tgt/oracle"),
    ]
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    for run in runs:
        runner.train(run)
        runner.evaluate(run)
    assert set(runner.timings) == {f"train/{r.name}" for r in runs} | {
        f"eval/{r.name}/{e.name}" for r in runs for e in r.evals
    }
    report = write_report(plan, shards, with_figures=False).read_text()
    # A partial run's header counts the runs that finished, not the plan's.
    assert f"3 of {len(plan.runs)} training runs" in report
    assert "by `adaptlps-benchmark run`" in report
    table2 = report.split("## Table II")[1].split("\n## ")[0]
    code = next(line for line in report.splitlines() if line.startswith("- **Code:**"))
    assert "shard stores were written at" in code  # the commits that wrote them, from attrs
    assert "runs were trained at" in code  # and those that trained the runs (result.json)
    rows = {line.split(" | ")[0].strip("| "): line for line in table2.splitlines() if "|" in line}
    metrics = {k: v.rsplit("|", 2)[0] for k, v in rows.items()}  # the gap closed may be n/a
    assert "n/a" not in metrics["AdaptLPS"] and "n/a" not in metrics["Target oracle"]
    assert rows["GCA"].count("n/a") >= 10  # not run
    assert (cfg.runs_dir / "synth/adaptlps/s0/eval-target-no-calibration.json").exists()

    # benchmarks/bench_pdc_lite.py evaluates as the runs' own evaluations do: its first two
    # columns are their numbers.
    spec = importlib.util.spec_from_file_location(
        "bench_pdc_lite", Path(__file__).parents[2] / "benchmarks" / "bench_pdc_lite.py"
    )
    bench_pdc_lite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_pdc_lite)
    adapt = cfg.runs_dir / "synth/adaptlps/s0"
    parts = bench_pdc_lite.analyse(str(adapt / "best.pt"), str(shards), 0.99)
    for column, ev in (("none", "target-no-calibration"), ("pdc-lite", "target")):
        recorded = json.loads((adapt / f"eval-{ev}.json").read_text())["metrics"]
        assert parts["pq"][column]["PQ"] == pytest.approx(recorded["PQ"]), column
    assert set(parts["pq"]) == {
        "none",
        "pdc-lite",
        "pdc-lite mean only",
        "pdc-lite variance only",
        "pdc-lite without far returns",
    }
    assert 0.0 < parts["far_share_of_target_returns"] < 1.0 and parts["variance_ratio"]["min"] > 0


def test_a_sensor_matched_run_trains_on_its_dataset_and_is_tested_on_the_target(
    tmp_path, write_store
):
    from dataclasses import replace

    plan, shards = _tiny_plan(tmp_path, write_store)
    # The control's dataset: target stores of its own (other scans than the pair's target).
    matched = ("synth-src", "synth-matched")
    for split, n, seed in (("train", 4, 7), ("val", 3, 8)):
        write_store(
            shards / f"matched-{split}.zarr", "target", split, n, seed=seed, datasets=matched
        )
    plan = make_plan(replace(plan.config, sensor_matched={"synth": "synth-matched"}))
    run = plan.run("synth/sensor-matched")
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    for name in ("synth/source-only/s0", "synth/adaptlps/s0", "synth/sensor-matched"):
        runner.train(plan.run(name))
        runner.evaluate(plan.run(name))
    assert kept_checkpoints(plan) == ["synth/adaptlps/s0", "synth/source-only/s0"]
    out = plan.config.runs_dir / run.name
    epoch = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert epoch["target_val"]["scans"] == 3  # selected on its own val scans (the target has 2)
    ev = json.loads((out / "eval-target.json").read_text())
    assert ev["dataset"] == "synth-tgt" and ev["role"] == "target"  # tested on the pair's target
    report = write_report(plan, shards, with_figures=False).read_text()
    table2 = report.split("## Table II")[1].split("\n## ")[0]
    row = next(line for line in table2.splitlines() if line.startswith("| Source scenes"))
    assert "n/a" not in row.rsplit("|", 3)[0] and "sensor gap closed" in table2
    apart = report.split("### The gap taken apart")[1].split("\n## ")[0]
    row = next(line for line in apart.splitlines() if line.startswith("| synth |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # every PQ from the runs' own evaluations (the oracle is not trained here; the tiny models'
    # PQ is 0, so the shares are n/a)
    assert "n/a" not in cells[1:4] + cells[5:8] and cells[8] == "n/a"
    for name in ("synth/source-only/s0", "synth/adaptlps/s0", "synth/sensor-matched"):
        ev = json.loads((plan.config.runs_dir / name / "eval-matched.json").read_text())
        assert ev["dataset"] == "synth-matched", name


@pytest.mark.slow
def test_every_run_evaluation_and_the_report_on_tiny_stores(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    cfg = plan.config
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    for run in plan.runs:
        runner.train(run)
        runner.evaluate(run)
    for run in plan.runs:
        assert (cfg.runs_dir / run.name / "result.json").exists(), run.name
        for ev in run.evals:
            assert (cfg.runs_dir / run.name / f"eval-{ev.name}.json").exists()
    # a rerun does nothing
    before = dict(runner.timings)
    for run in plan.runs:
        runner.train(run)
        runner.evaluate(run)
    assert runner.timings == before
    report = write_report(plan, shards).read_text()
    assert "## Table II" in report and "| AdaptLPS |" in report
    assert "n/a" not in report.split("## Table II")[1].split("## ")[0].split("Target oracle")[0]
    learned = report.split("## Did the runs learn")[1].split("\n## ")[0]
    for run in plan.runs:  # every run's row, with its weights' change and the adapting verdicts
        assert f"| `{run.name}` | " in learned, run.name
    assert "ot_mass" in learned and ("learned" in learned or "not learned" in learned)
    figures = cfg.report.parent / "bench-figures"
    assert (figures / "qualitative-synth.png").exists() and (figures / "per-class-pq.png").exists()


def test_a_failed_run_is_recorded_and_the_runs_built_on_it_skipped(tmp_path, write_store):
    import json

    from adaptlps.shared.errors import AdaptLPSError

    plan, shards = _tiny_plan(tmp_path, write_store)
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    ran = []

    def train(run):
        if run.name == "synth/source-only/s0":
            raise AdaptLPSError("boom")
        ran.append(run.name)

    runner.data = runner.preprocess = runner.extras = lambda: None
    runner.train, runner.evaluate = train, lambda run: None
    failed = runner.all()
    assert failed["synth/source-only/s0"] == "boom"
    for method in ("gca", "udabp", "adaptlps"):
        assert "not run" in failed[f"synth/{method}/s0"]
    assert ran == ["synth-tgt/oracle", "synth-src/raw-source"]  # the others went on
    assert json.loads((plan.config.runs_dir / "failed.json").read_text()) == failed
    report = write_report(plan, shards, with_figures=False).read_text()
    assert "**4 run(s) failed**" in report and "`synth/source-only/s0`: boom" in report


def test_a_resumed_run_keeps_the_timings_of_steps_it_found_done(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    runner._timed("preprocess/synth", 12.0, computed={"raycast": 4})
    runner._timed("train/synth/source-only/s0", 30.0)
    rerun = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)  # reads timings.json
    rerun._timed("preprocess/synth", 0.1, cached=True, computed={"raycast": 0})
    assert rerun.timings["preprocess/synth"]["seconds"] == 12.0
    rerun._timed("preprocess/synth", 9.0, computed={"raycast": 4})  # recomputed: measured again
    assert rerun.timings["preprocess/synth"]["seconds"] == 9.0
    # Steps the plan no longer has (a control taken out of pipelines.toml) cost it nothing.
    rerun._timed("train/synth/sensor-matched", 600.0)
    rerun._timed("preprocess/synth-matched", 60.0)
    report = write_report(plan, shards, with_figures=False, command="report").read_text()
    assert "**Run time:** 0.7 min, the sum of its steps" in report  # 9 s + 30 s
    assert "by `adaptlps-benchmark report` from what the runs left" in report


def test_input_statistics_of_a_store(tmp_path, write_store):
    import numpy as np
    import zarr

    from adaptlps.bench.report import input_statistics

    path = write_store(tmp_path / "t.zarr", "target", "val", 6, seed=0)
    stats = input_statistics(path, max_scans=3)
    g = zarr.open_group(str(path), mode="r")
    mask, image = g["mask"][[0, 2, 5]], g["range_image"][[0, 2, 5]]
    assert stats["returns"] == pytest.approx(mask.mean())
    assert stats["z_m"] == pytest.approx(float(image[:, 3][mask].mean()), rel=1e-5)
    assert stats["intensity"] == pytest.approx(float(image[:, 4][mask].mean()), rel=1e-5)
    assert input_statistics(tmp_path / "missing.zarr") is None
    assert np.isfinite(stats["range_m"])


def test_the_data_step_streams_the_script_and_keeps_the_first_timing(tmp_path, write_store):
    import subprocess

    plan, shards = _tiny_plan(tmp_path, write_store)
    script = tmp_path / "root" / "scripts" / "demo-data.sh"
    script.parent.mkdir(parents=True)
    script.write_text('echo "demo-data: wrote data/demo/kitti"\nsleep 0.2\n')
    lines = []
    runner = Runner(plan, tmp_path / "root", log=lines.append, shards=shards)
    runner.data()
    assert "demo-data: wrote data/demo/kitti" in lines
    first = runner.timings["data"]["seconds"]
    assert first >= 0.2
    script.write_text('echo "demo-data: data/demo/kitti is up to date"\n')
    runner.data()  # nothing generated: the first run's time stays
    assert runner.timings["data"]["seconds"] == first
    script.write_text("exit 3\n")
    with pytest.raises(subprocess.CalledProcessError):
        runner.data()
    # A plan with sensor-matched controls asks the script for those, no others.
    from dataclasses import replace

    script.write_text('echo "demo-data: args $*"\n')
    matched = make_plan(replace(plan.config, sensor_matched={"synth": "synth-matched"}))
    lines.clear()
    Runner(matched, tmp_path / "root", log=lines.append, shards=shards).data()
    assert "demo-data: args --sensor-matched=synth-matched" in lines


def test_the_runner_says_what_is_left(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    assert runner._eta() == f"; {len(plan.runs)} runs left"  # nothing measured yet
    done = [plan.run("synth/source-only/s0"), plan.run("synth/adaptlps/s0")]
    for run, seconds in zip(done, (1800.0, 300.0), strict=True):
        (plan.config.runs_dir / run.name).mkdir(parents=True)
        (plan.config.runs_dir / run.name / "result.json").write_text("{}")
        runner.timings[f"train/{run.name}"] = {"seconds": seconds, "steps": run.settings["steps"]}
    left = [r for r in plan.runs if r not in done]
    rate = {False: 1800.0 / 2, True: 300.0 / 1}  # seconds per step, from scratch / fine-tuning
    hours = sum(rate[bool(r.init_from)] * r.settings["steps"] for r in left) / 3600
    assert runner._eta() == f"; {len(left)} runs left, about {hours:.1f} h of training"
    # A timed run whose result is gone (trained again) is left too, at its measured rate.
    (plan.config.runs_dir / done[1].name / "result.json").unlink()
    hours += rate[True] * done[1].settings["steps"] / 3600
    assert runner._eta() == f"; {len(left) + 1} runs left, about {hours:.1f} h of training"


def test_the_results_folder_keeps_only_the_checkpoints_a_later_step_reads(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    runs_dir = plan.config.runs_dir
    kept = kept_checkpoints(plan)
    assert kept == ["synth/adaptlps/s0", "synth/source-only/s0"]
    files = [f"{r.name}/{f}" for r in plan.runs for f in ("best.pt", "last.pt", "result.json")]
    files += ["timings.json", "extra/fidelity.json", "synth/gca/s0.train.log", "timings.tmp"]
    for f in files:
        (runs_dir / f).parent.mkdir(parents=True, exist_ok=True)
        (runs_dir / f).write_text("x")
    subprocess.run(["git", "init", "-q", str(runs_dir)], check=True)
    out = subprocess.run(
        ["git", "-C", str(runs_dir), "check-ignore", "--stdin"],
        input="\n".join(files),
        capture_output=True,
        text=True,
    ).stdout.split()
    shown = {f"{name}/best.pt" for name in kept}
    assert set(out) == {f for f in files if f.endswith((".pt", ".log", ".tmp")) and f not in shown}


def test_a_drawn_panel_stands_while_its_runs_are_unchanged(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    runs_dir, fig_dir = plan.config.runs_dir, tmp_path / "figures"
    names = [f"synth/{m}/s0" for m in COMPARED]
    for name in names:
        (runs_dir / name).mkdir(parents=True)
        (runs_dir / name / "result.json").write_text('{"commit": "a"}')
    fig_dir.mkdir()
    (fig_dir / "qualitative-synth.png").write_bytes(b"drawn on the machine that trained")
    (runs_dir / "extra").mkdir()
    drawn = {"qualitative-synth.png": _result_stamps(runs_dir, names)}
    (runs_dir / "extra" / "figures.json").write_text(json.dumps(drawn))
    panel = "![qualitative synth](figures/qualitative-synth.png)"
    # No checkpoint here (they are not tracked): the panel drawn from these results stands ...
    assert panel in _figures(plan, runs_dir, shards, fig_dir, file_lookup(runs_dir))
    # ... and not once one of its runs was trained again.
    (runs_dir / names[-1] / "result.json").write_text('{"commit": "b"}')
    assert panel not in _figures(plan, runs_dir, shards, fig_dir, file_lookup(runs_dir))


def test_a_run_trained_elsewhere_but_not_evaluated_is_trained_again(tmp_path, write_store):
    plan, shards = _tiny_plan(tmp_path, write_store)
    runner = Runner(plan, Path.cwd(), log=lambda _: None, shards=shards)
    commands = []
    runner._command = lambda args, log: commands.append(args) or 1.0
    run = plan.run("synth/gca/s0")
    out = plan.config.runs_dir / run.name
    out.mkdir(parents=True)
    (out / "result.json").write_text("{}")
    (out / "best.pt").write_text("x")
    runner.train(run)  # its checkpoint is here: only the evaluations are left
    assert commands == []
    (out / "best.pt").unlink()  # the results came through git, the checkpoint did not
    runner.train(run)
    assert len(commands) == 1 and commands[0][0].endswith("adaptlps-train")
    assert not out.exists()  # started again from nothing
    out.mkdir()
    (out / "result.json").write_text("{}")
    for ev in run.evals:
        (out / f"eval-{ev.name}.json").write_text("{}")
    runner.train(run)  # evaluated too: nothing left to do
    assert len(commands) == 1


def test_the_commands_name_paths_inside_the_root_relative_to_it(tmp_path, write_store):
    # What they record (result.json, evaluations, checkpoints) is committed: no machine's paths.
    plan, shards = _tiny_plan(tmp_path, write_store)
    runner = Runner(plan, tmp_path, log=lambda _: None, shards=shards)
    commands = []
    runner._command = lambda args, log: commands.append(args) or 1.0
    runner.train(plan.run("synth/gca/s0"))
    (args,) = commands
    assert not any(str(tmp_path) in a for a in args[1:])
    assert "out_dir=runs/synth/gca/s0" in args and "shards" in args
