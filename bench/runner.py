"""Execute a benchmark plan: data, preprocessing, training runs, evaluations, extra measurements.

Every step leaves a file that says it is done, and a rerun skips what is done, so an interrupted
benchmark resumes (a training run killed half-way resumes from its last.pt):

* the synthetic worlds: ``scripts/demo-data.sh`` (its own stamps);
* preprocessing: the pipeline's stage cache (a rerun does no work);
* a run: ``<runs_dir>/<run>/result.json``; an evaluation: ``<run>/eval-<name>.json``;
* the measurements: ``<runs_dir>/extra/*.json|txt``.

The results are small and meant to be committed, so that a run longer than a machine's session is
resumed on another: the runner writes ``<runs_dir>/.gitignore``, which leaves out logs, temporary
files and every checkpoint but those a later step reads (``kept_checkpoints``).

Training and evaluation run as the commands a user types (``adaptlps-train``, ``adaptlps-eval``),
one process each, their output in ``<run>/train.log`` and ``<run>/eval-<name>.log``. Wall times go
to ``<runs_dir>/timings.json``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from statistics import median

from adaptlps.bench.plan import ADAPTING, Plan, Run, train_args
from adaptlps.bench.report import calibration_evaluations
from adaptlps.shared.errors import AdaptLPSError

__all__ = ["Runner", "kept_checkpoints"]


def kept_checkpoints(plan: Plan) -> list[str]:
    """The runs whose ``best.pt`` a later step reads.

    They are the fine-tuning runs' starting models, the main pair's first-seed source-only and
    AdaptLPS models (the extra measurements) and every first-seed AdaptLPS model of a pair with a
    sensor-matched control (tested on its scans too).

    The report's qualitative figures read checkpoints too, but once drawn a figure is reused
    while its runs' results are unchanged (``report._figures``), so theirs need not travel.
    """
    main, seed = plan.config.main_pair.name, plan.config.seeds[0]
    names = {r.init_from for r in plan.runs if r.init_from}
    names |= {f"{main}/source-only/s{seed}", f"{main}/adaptlps/s{seed}"}
    # An evaluation added later (on a sensor-matched control's scans) reads these too.
    names |= {f"{pair}/adaptlps/s{seed}" for pair in plan.config.sensor_matched}
    return sorted(n for n in names if any(r.name == n for r in plan.runs))


GITIGNORE = """\
# Written by adaptlps-benchmark. What a benchmark run leaves here is small and tracked, so that a
# run longer than a machine's session is committed part-done and resumed on another; left out
# are logs, temporary files and the checkpoints no later step reads.
*.log
*.tmp
*.tmp-*
*.pt
"""


class Runner:
    """Runs a plan from the repository root (where pipelines.toml and scripts/ are).

    Args:
        plan: what to run.
        root: the folder holding pipelines.toml (commands run there).
        log: where progress lines go.
        workers: preprocessing processes.
        shards: the shards folder (default: pipelines.toml's [run] shards_dir).
    """

    def __init__(
        self,
        plan: Plan,
        root: Path,
        log: Callable[[str], None] = print,
        workers: int = 2,
        shards: str | Path | None = None,
    ):
        self.plan, self.root, self.log, self.workers = plan, Path(root), log, workers
        self.runs_dir = plan.config.runs_dir
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.timings_path = self.runs_dir / "timings.json"
        keep = "".join(f"!/{name}/best.pt\n" for name in kept_checkpoints(plan))
        (self.runs_dir / ".gitignore").write_text(GITIGNORE + keep)
        self.timings = (
            json.loads(self.timings_path.read_text()) if self.timings_path.exists() else {}
        )
        self.bin = Path(sys.executable).parent
        self.t0 = time.perf_counter()
        if shards is None:
            from adaptlps.preprocess.config import load_config

            shards = load_config(plan.config.config_path).run.shards_dir
        self.shards = self._arg(Path(shards))

    # -- bookkeeping --

    def _arg(self, path: Path) -> str:
        # A path for the commands, which run from root: relative to it where it lies inside, so
        # that what they record (result.json, evaluations, checkpoints) names no machine's paths.
        try:
            return str(Path(path).resolve().relative_to(self.root.resolve()))
        except ValueError:
            return str(path)

    def _say(self, message: str) -> None:
        self.log(f"[{time.perf_counter() - self.t0:7.0f} s] {message}")

    def _timed(self, key: str, seconds: float, cached: bool = False, **extra) -> None:
        """Record a step's wall time (a cached step keeps what the run that did it measured)."""
        if cached and key in self.timings:
            return
        self.timings[key] = {"seconds": round(seconds, 2), **extra}
        tmp = self.timings_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.timings, indent=2))
        os.replace(tmp, self.timings_path)

    def _command(self, args: list[str], log_path: Path) -> float:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        with open(log_path, "w") as out:
            code = subprocess.call(args, cwd=self.root, stdout=out, stderr=subprocess.STDOUT)
        seconds = time.perf_counter() - t
        if code != 0:
            tail = log_path.read_text().strip().splitlines()[-5:]
            raise AdaptLPSError(
                f"{' '.join(args[:3])} ... failed (exit {code}); see {log_path}:\n  "
                + "\n  ".join(tail)
            )
        return seconds

    # -- the steps --

    def all(self) -> dict[str, str]:
        """Everything, in order; a run that fails is recorded and the others go on.

        Returns:
            run name -> why it failed (also in ``<runs_dir>/failed.json``; the report lists it).
            A rerun tries the failed runs again.
        """
        self.data()
        self.preprocess()
        failed: dict[str, str] = {}
        for run in self.plan.runs:
            if run.init_from in failed:
                failed[run.name] = f"not run: the model it fine-tunes ({run.init_from}) failed"
                continue
            try:
                self.train(run)
                self.evaluate(run)
            except AdaptLPSError as err:
                failed[run.name] = str(err)
                self._say(f"FAILED {run.name}: {str(err).splitlines()[0]}")
        try:
            self.extras()
        except AdaptLPSError as err:
            failed["extra measurements"] = str(err)
        tmp = self.runs_dir / "failed.json.tmp"
        tmp.write_text(json.dumps(failed, indent=2))
        os.replace(tmp, self.runs_dir / "failed.json")
        # A resumed run adds its time to the sessions before it.
        before = self.timings.get("benchmark", {})
        self._timed(
            "benchmark",
            before.get("seconds", 0.0) + time.perf_counter() - self.t0,
            sessions=before.get("sessions", 1 if before else 0) + 1,
        )
        return failed

    def data(self) -> None:
        """The synthetic worlds (skipped when their stamps exist)."""
        self._say("synthetic worlds (scripts/demo-data.sh)")
        env = dict(os.environ, BIN=str(self.bin))
        t = time.perf_counter()
        cmd = ["bash", "scripts/demo-data.sh"]
        controls = sorted(self.plan.config.sensor_matched.values())
        if controls:  # the plan's sensor-matched controls, no others
            cmd.append("--sensor-matched=" + ",".join(controls))
        wrote = False  # the script says "wrote" for each dataset it generated
        with subprocess.Popen(
            cmd, cwd=self.root, env=env, stdout=subprocess.PIPE, text=True
        ) as proc:
            for line in proc.stdout:
                self.log(line.rstrip())
                wrote = wrote or "wrote" in line
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, cmd)
        self._timed("data", time.perf_counter() - t, cached=not wrote)

    def preprocess(self) -> None:
        """Virtual, target and source shards of every pair (the stage cache makes reruns free)."""
        from adaptlps.preprocess.config import load_config
        from adaptlps.preprocess.executor import make_executor
        from adaptlps.preprocess.runner import Pipeline

        cfg = load_config(self.plan.config.config_path)
        for pair_cfg, uncorrected in self.plan.preprocessing():
            pair = cfg.pair(pair_cfg.name)
            if uncorrected:  # the ablation's M1 also needs stores without pose correction
                shards = replace(pair.stages.shards, uncorrected=True)
                pair = replace(pair, stages=replace(pair.stages, shards=shards))
            self._say(f"preprocessing {pair.name}{' (+ uncorrected)' if uncorrected else ''}")
            t = time.perf_counter()
            with make_executor(self.workers, None) as ex:
                report = Pipeline(cfg, ex, progress=False).virtual_scans(pair)
            seconds = time.perf_counter() - t
            stage_s = {k: round(v, 2) for k, v in report.seconds.items()}
            self._timed(
                f"preprocess/{pair.name}",
                seconds,
                cached=not any(report.computed.values()),
                computed=dict(report.computed),
                stage_seconds=stage_s,
            )
        # The sensor-matched controls: target stores, with their pair's stage parameters.
        for pair_cfg in self.plan.config.pairs:
            dataset = self.plan.config.sensor_matched.get(pair_cfg.name)
            if not dataset:
                continue
            self._say(f"preprocessing {dataset} (sensor-matched control of {pair_cfg.name})")
            t = time.perf_counter()
            with make_executor(self.workers, None) as ex:
                stages = cfg.pair(pair_cfg.name).stages
                report = Pipeline(cfg, ex, progress=False).dataset_shards(
                    dataset, ("target",), stages
                )
            self._timed(
                f"preprocess/{dataset}",
                time.perf_counter() - t,
                cached=not any(report.computed.values()),
                computed=dict(report.computed),
            )

    def train(self, run: Run) -> None:
        """One training run (skipped when done; resumed when interrupted)."""
        out = self.runs_dir / run.name
        if (out / "result.json").exists():
            if (out / "best.pt").exists() or all(
                (out / f"eval-{ev.name}.json").exists() for ev in run.evals
            ):
                return
            # Trained on another machine, which left before evaluating it: its checkpoint did
            # not travel (.gitignore), so train it again.
            shutil.rmtree(out)
        args = [
            str(self.bin / "adaptlps-train"),
            self.shards,
            *train_args(run, Path(self._arg(self.runs_dir))),
        ]
        if (out / "last.pt").exists():
            args.append("--resume")
        elif out.exists():
            shutil.rmtree(out)  # a run that never checkpointed: start it again
        self._say(f"train {run.name} ({run.method}, {run.settings['steps']} steps){self._eta()}")
        seconds = self._command(args, out.parent / f"{out.name}.train.log")
        self._timed(f"train/{run.name}", seconds, steps=run.settings["steps"])

    def _eta(self) -> str:
        # The runs left and their time at the measured seconds per step: the median over the
        # runs trained so far, from scratch and fine-tuning apart (a fine-tuning step also runs
        # the target side and the adaptation loss).
        rates: dict[bool, list[float]] = {False: [], True: []}
        left: list[Run] = []
        for r in self.plan.runs:
            t = self.timings.get(f"train/{r.name}")
            if t and t.get("steps"):
                rates[bool(r.init_from)].append(t["seconds"] / t["steps"])
            # A run timed before is left too when its result is gone (trained again for an
            # evaluation whose checkpoint did not travel).
            if not (self.runs_dir / r.name / "result.json").exists():
                left.append(r)
        if not all(rates.values()):
            return f"; {len(left)} runs left"
        rate = {k: median(v) for k, v in rates.items()}
        seconds = sum(rate[bool(r.init_from)] * r.settings["steps"] for r in left)
        return f"; {len(left)} runs left, about {seconds / 3600:.1f} h of training"

    def evaluate(self, run: Run) -> None:
        """The run's evaluations of its best checkpoint (each skipped when done)."""
        out = self.runs_dir / run.name
        for ev in run.evals:
            path = out / f"eval-{ev.name}.json"
            if path.exists():
                continue
            args = [
                str(self.bin / "adaptlps-eval"),
                self._arg(out / "best.pt"),
                self.shards,
                "--json",
                str(path),
                "--calibration",
                ev.calibration,
                "--dataset",
                ev.dataset,
                "--role",
                ev.role,
                "--workers",
                "1",
            ]
            seconds = self._command(args, out / f"eval-{ev.name}.log")
            self._timed(f"eval/{run.name}/{ev.name}", seconds)

    def extras(self) -> None:
        """The extra measurements: fidelity, PDC against PDC-Lite, OT solver, training step."""
        extra = self.runs_dir / "extra"
        extra.mkdir(exist_ok=True)
        main = self.plan.config.main_pair
        fidelity = extra / "fidelity.json"
        if not fidelity.exists():
            self._say(f"fidelity of {main.name}")
            seconds = self._command(
                [
                    str(self.bin / "adaptlps-preprocess"),
                    "fidelity",
                    "--pair",
                    main.name,
                    "--no-progress",
                    "--json",
                    str(fidelity),
                ],
                extra / "fidelity.log",
            )
            self._timed("extra/fidelity", seconds)
        seed = self.plan.config.seeds[0]
        # PDC against PDC-Lite on the main pair's AdaptLPS model: the run's own evaluations are
        # its none and PDC-Lite rows (report.calibration_evaluations), so only PDC runs here.
        adapt = self.plan.run(f"{main.name}/adaptlps/s{seed}")
        own = calibration_evaluations(self.plan, self.runs_dir)
        for calibration in ("none", "pdc-lite", "pdc"):
            path = extra / f"calibration-{calibration}.json"
            if path.exists() or calibration in own:
                continue
            self._say(f"calibration {calibration} on {adapt.name}")
            args = [
                str(self.bin / "adaptlps-eval"),
                self._arg(self.runs_dir / adapt.name / "best.pt"),
                self.shards,
                "--json",
                str(path),
                "--calibration",
                calibration,
                "--workers",
                "1",
            ]
            seconds = self._command(args, extra / f"calibration-{calibration}.log")
            self._timed(f"extra/calibration-{calibration}", seconds)
        # PDC-Lite's mean and variance apart, on every pair's first-seed models.
        pdc_json = extra / "pdc_lite.json"
        models = [
            self.runs_dir / f"{pair.name}/{method}/s{seed}" / "best.pt"
            for pair in self.plan.config.pairs
            for method in ("source-only", "adaptlps")
        ]
        models = [self._arg(m) for m in models if m.exists()]
        if not pdc_json.exists() and models:
            self._say("PDC-Lite's mean and variance apart (benchmarks/bench_pdc_lite.py)")
            tmp = extra / "pdc_lite.json.tmp"
            args = [str(self.bin / "python"), "benchmarks/bench_pdc_lite.py", self.shards]
            seconds = self._command([*args, *models, "--json", str(tmp)], extra / "pdc_lite.txt")
            os.replace(tmp, pdc_json)
            self._timed("extra/pdc_lite", seconds)
        ot_log = extra / "bench_ot.txt"
        if not ot_log.exists():
            self._say("OT solver against POT (benchmarks/bench_ot.py)")
            tmp = extra / "bench_ot.tmp"
            seconds = self._command(
                [
                    str(self.bin / "python"),
                    "benchmarks/bench_ot.py",
                    "--n",
                    *(str(n) for n in self.plan.config.ot_sizes),
                    "--reg",
                    "0.05",
                    "--repeat",
                    "5",
                ],
                tmp,
            )
            os.replace(tmp, ot_log)
            self._timed("extra/bench_ot", seconds)
        # The step of each method on the same batches, stepped in turn (they share the load).
        step_log = extra / "adapt_step.txt"
        methods = [f"{main.name}/{m}/s{seed}" for m in ("source-only", *ADAPTING)]
        nograd = f"{main.name}/ablation-M6-nograd/s{seed}"
        methods += [nograd] if any(r.name == nograd for r in self.plan.runs) else []
        init = self.runs_dir / methods[0] / "best.pt"
        if not step_log.exists() and init.exists():
            self._say("training step per method (benchmarks/bench_adapt_step.py)")
            tmp = extra / "adapt_step.tmp"
            args = [
                str(self.bin / "python"),
                "benchmarks/bench_adapt_step.py",
                self.shards,
                "--runs",
                *methods,
                "--init",
                self._arg(init),
                "--steps",
                "8",
                "--json",
                str(extra / "adapt_step.json"),
                "--config",
                str(self.plan.config.config_path),
                *(["--quick"] if self.plan.config.quick else []),
            ]
            seconds = self._command(args, tmp)
            os.replace(tmp, step_log)
            self._timed("extra/adapt_step", seconds)
