"""The benchmark's plan: which runs and evaluations make the paper's tables, from pipelines.toml.

A pure function of the configuration (``make_plan``): no file is read but pipelines.toml, nothing
is run. The runner executes the plan in order, every table's first seed before any later seed;
the tables read what the evaluations wrote.

The runs (paper section IV; ``P`` a pair ``S -> T``, ``k`` a seed):

* ``P/source-only/s{k}``: the task loss on P's virtual scans (pose corrected), no adaptation.
* ``P/{gca,udabp,adaptlps}/s{k}``: each fine-tunes ``P/source-only/s{k}`` for ``adapt_steps``
  (with the ``[benchmark.adapt]`` settings on top of ``[benchmark.train]``).
  GCA and UDABP run as published (no IMN, no PDC-Lite); AdaptLPS with every component.
* ``T/oracle``: trained on T's labelled training scans, the upper bound (first seed).
* ``P/sensor-matched``: trained as the oracle is, on ``sensor_matched[P]``: S's worlds recorded
  by T's sensor in T's format (the same scenes as S's), tested on T (first seed). What a model
  reaches once the sensor gap alone is gone: the bound on a sensor adaptation, and with the
  oracle it splits a pair's gap into a sensor part and a scene part.
* ``S/raw-source``: trained on S's own scans at S's resolution (Table I, rows S -> *).
* the ablation on the main pair (Table IV), every seed: M1 = source-only on stores without pose
  correction, M2 = source-only, M3 = + IMN, M4 = M3 evaluated with PDC-Lite, M5 = + MS-FSOT with
  random sampling, M6 = + IAS (= AdaptLPS); and M6 with the paper's IMN, trained end to end only
  (``imn_weight = 0``; ours also regresses the monotone intensity map).
* the semantic-only variant (Table III) on ``semantic_pair`` (13-class datasets), one seed:
  source-only, GCA, UDABP and AdaptLPS with class-based sampling.

Every run is evaluated on T's validation scans (and Table I's cross-domain and in-domain tests);
``Eval.calibration`` says whether PDC-Lite recalibrates first. PDC-Lite's control, on the first
seed of every pair: source-only and AdaptLPS on P's virtual validation scans, as trained and with
PDC-Lite calibrated on P's virtual training scans (the domain it was trained on: it should change
next to nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from adaptlps.shared.config import from_table, read_toml
from adaptlps.shared.errors import ConfigError
from adaptlps.train.config import ADAPT_METHODS, BASELINE_METHODS, NO_ADAPTER, TrainConfig

__all__ = ["BenchmarkConfig", "Eval", "Pair", "Plan", "Run", "load_benchmark", "make_plan"]

# From the trainer's method registry, in the tables' order: GCA, UDABP, AdaptLPS.
BASELINES = BASELINE_METHODS
ADAPTING = ADAPT_METHODS
COMPARED = (NO_ADAPTER[0], *ADAPTING)  # Table II's rows: source-only, then the adapting methods


@dataclass(frozen=True)
class Pair:
    """A source -> target pair of pipelines.toml."""

    name: str
    source: str
    target: str


@dataclass(frozen=True)
class BenchmarkConfig:
    """The [benchmark] table (with [benchmark.quick] applied for the quick variant)."""

    pairs: tuple[Pair, ...]
    main_pair: Pair
    semantic_pair: Pair | None
    seeds: tuple[int, ...] = (0, 1, 2)
    source_steps: int = 360
    adapt_steps: int = 120
    steps_per_epoch: int = 40
    ablation: bool = True
    ot_sizes: tuple[int, ...] = (1024, 2048, 4096)
    sensor_matched: dict = field(default_factory=dict)  # pair name -> [datasets] entry
    runs_dir: Path = Path("runs/benchmark")
    report: Path = Path("reports/benchmark.md")
    train: dict = field(default_factory=dict)
    adapt: dict = field(default_factory=dict)
    quick: bool = False
    config_path: Path = Path("pipelines.toml")

    @property
    def adapt_calibrates(self) -> bool:
        """True when the AdaptLPS runs are evaluated after PDC-Lite (their ``pdc_lite``)."""
        return bool({**self.train, **self.adapt}.get("pdc_lite", TrainConfig.pdc_lite))


@dataclass(frozen=True)
class _BenchmarkTable:
    """The [benchmark] table as written: pairs by name, the rest as BenchmarkConfig has them."""

    pairs: tuple[str, ...] = ()
    main_pair: str = ""  # "": the first of pairs
    semantic_pair: str = ""  # "": no semantic-only variant
    seeds: tuple[int, ...] = BenchmarkConfig.seeds
    source_steps: int = BenchmarkConfig.source_steps
    adapt_steps: int = BenchmarkConfig.adapt_steps
    steps_per_epoch: int = BenchmarkConfig.steps_per_epoch
    ablation: bool = BenchmarkConfig.ablation
    ot_sizes: tuple[int, ...] = BenchmarkConfig.ot_sizes
    sensor_matched: dict = field(default_factory=dict)
    runs_dir: Path = BenchmarkConfig.runs_dir
    report: Path = BenchmarkConfig.report
    train: dict = field(default_factory=dict)
    adapt: dict = field(default_factory=dict)


# BenchmarkConfig's fields that _BenchmarkTable holds as written.
_AS_WRITTEN = (
    "seeds",
    "source_steps",
    "adapt_steps",
    "steps_per_epoch",
    "ablation",
    "ot_sizes",
    "sensor_matched",
)


def load_benchmark(config_path: str | Path = "pipelines.toml", quick: bool = False):
    """The benchmark configuration of a pipelines.toml.

    Relative paths (runs_dir, report) are relative to the file's folder.

    Raises:
        ConfigError: no [benchmark] table, unknown keys, unknown pairs, bad values.
    """
    path = Path(config_path)
    data = read_toml(path)
    if not data.get("benchmark"):
        raise ConfigError(f"{path}: no [benchmark] table")
    raw = dict(data["benchmark"])
    quick_raw = raw.pop("quick", {})
    table = from_table(_BenchmarkTable, raw, where="benchmark", file=path)
    # [benchmark.quick] changes the same keys; it is checked whether or not it is used.
    quick_table = from_table(
        _BenchmarkTable, quick_raw, where="benchmark.quick", file=path, base=table
    )
    if quick:
        table = quick_table
    pairs_table = data.get("pairs", {})

    def pair(name: str, key: str) -> Pair:
        if name not in pairs_table:
            raise ConfigError(
                f"{path}: [benchmark] {key} = {name!r} is not a [pairs] entry; "
                f"known: {sorted(pairs_table)}"
            )
        entry = pairs_table[name]
        return Pair(name, entry["source"], entry["target"])

    pairs = tuple(pair(n, "pairs") for n in table.pairs)
    if not pairs:
        raise ConfigError(f"{path}: [benchmark] pairs is empty")
    main = pair(table.main_pair or pairs[0].name, "main_pair")
    if main not in pairs:
        pairs = (main, *pairs)
    base = path.resolve().parent
    cfg = BenchmarkConfig(
        pairs=pairs,
        main_pair=main,
        semantic_pair=pair(table.semantic_pair, "semantic_pair") if table.semantic_pair else None,
        runs_dir=base / table.runs_dir,
        report=base / table.report,
        train=table.train,
        adapt=table.adapt,
        quick=quick,
        config_path=path,
        **{k: getattr(table, k) for k in _AS_WRITTEN},
    )
    for name in ("source_steps", "adapt_steps", "steps_per_epoch"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{path}: [benchmark] {name} must be at least 1")
    if not cfg.seeds:
        raise ConfigError(f"{path}: [benchmark] seeds is empty")
    _check_sensor_matched(cfg, data.get("datasets", {}), path)
    return cfg


def _check_sensor_matched(cfg: BenchmarkConfig, datasets: dict, path: Path) -> None:
    # Each entry names a pair of the benchmark and a dataset recorded by that pair's target
    # sensor (else it would not remove the sensor gap).
    by_name = {p.name: p for p in cfg.pairs}
    for pair_name, dataset in cfg.sensor_matched.items():
        where = f"{path}: [benchmark] sensor_matched.{pair_name}"
        if pair_name not in by_name:
            raise ConfigError(f"{where}: not one of the benchmark's pairs {sorted(by_name)}")
        if not isinstance(dataset, str) or dataset not in datasets:
            raise ConfigError(f"{where} = {dataset!r} is not a [datasets] entry")
        target = by_name[pair_name].target
        want, got = datasets.get(target, {}).get("sensor"), datasets[dataset].get("sensor")
        if got != want:
            raise ConfigError(
                f"{where}: {dataset!r} records with sensor {got!r}, the target {target!r} with "
                f"{want!r}; a sensor-matched control needs the target's sensor"
            )


@dataclass(frozen=True)
class Eval:
    """One evaluation of a run's best checkpoint: its JSON is ``<run>/eval-<name>.json``."""

    name: str
    dataset: str
    role: str = "target"
    calibration: str = "none"


@dataclass(frozen=True)
class Run:
    """One training run.

    Attributes:
        name: its folder under runs_dir, e.g. ``kitti-to-nuscenes/adaptlps/s0``.
        method: the trainer's --method.
        settings: TrainConfig settings (key -> value), the benchmark's [benchmark.train] included.
        init_from: the run whose best checkpoint it fine-tunes, or "".
        evals: its evaluations.
        tags: what the tables know it as, e.g. ("table2", pair name, method label, seed).
    """

    name: str
    method: str
    settings: dict
    init_from: str = ""
    evals: tuple[Eval, ...] = ()
    tags: tuple = ()


@dataclass(frozen=True)
class Plan:
    """The runs in the order they must run (every init_from before its user)."""

    config: BenchmarkConfig
    runs: tuple[Run, ...]

    def run(self, name: str) -> Run:
        """The run of a name."""
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)

    def tagged(self, *prefix) -> list[Run]:
        """The runs whose tags start with ``prefix``."""
        return [r for r in self.runs if r.tags[: len(prefix)] == prefix]

    def preprocessing(self) -> list[tuple[Pair, bool]]:
        """(pair, also without pose correction) for every pair the runs need."""
        out = [(p, self.config.ablation and p == self.config.main_pair) for p in self.config.pairs]
        if self.config.semantic_pair is not None:
            out.append((self.config.semantic_pair, False))
        return out


def make_plan(cfg: BenchmarkConfig) -> Plan:
    """Every run and evaluation of the benchmark (see the module docstring)."""
    runs: list[Run] = []
    first = cfg.seeds[0]

    def settings(pair: Pair, seed: int, steps: int, **extra) -> dict:
        return {
            **cfg.train,
            "seed": seed,
            "steps": steps,
            "steps_per_epoch": cfg.steps_per_epoch,
            "source_dataset": pair.source,
            "target_dataset": pair.target,
            "progress": False,
            **extra,
        }

    def adapt_settings(method: str, semantic: bool = False) -> dict:
        extra = dict(cfg.adapt)
        if method in BASELINES:
            extra.update(imn=False, pdc_lite=False)
        if semantic:
            extra.update(semantic_only=True, label_space="sem13")
        return extra

    def control(seed: int) -> tuple[Eval, ...]:
        # PDC-Lite's control: calibrated on the domain the model was trained on.
        if seed != first:
            return ()
        return (
            Eval("virtual", "", role="virtual"),
            Eval("virtual-pdc-lite", "", role="virtual", calibration="pdc-lite"),
        )

    # Oracles: one per target dataset (first seed), the upper bound of Table II: first, since
    # every pair's gap is measured against them.
    for target in dict.fromkeys(p.target for p in cfg.pairs):
        pair = next(p for p in cfg.pairs if p.target == target)
        runs.append(
            Run(
                f"{target}/oracle",
                "oracle",
                settings(pair, first, cfg.source_steps),
                evals=(Eval("target", target),),
                tags=("oracle", target),
            )
        )

    def on_matched(pair: Pair, seed: int) -> tuple[Eval, ...]:
        # The first seed's no adaptation and AdaptLPS (as trained) are also tested on the
        # sensor-matched control's validation scans: the source's own scenes as the target's
        # sensor records them, where no scene gap is left.
        dataset = cfg.sensor_matched.get(pair.name)
        return (Eval("matched", dataset),) if dataset and seed == first else ()

    # The sensor-matched controls (first seed), beside the oracles they are compared with;
    # tested on the target and on their own validation scans (which selected their epoch).
    for pair in cfg.pairs:
        dataset = cfg.sensor_matched.get(pair.name)
        if dataset:
            runs.append(
                Run(
                    f"{pair.name}/sensor-matched",
                    "oracle",
                    settings(pair, first, cfg.source_steps, target_dataset=dataset),
                    evals=(Eval("target", pair.target), Eval("matched", dataset)),
                    tags=("matched", pair.name),
                )
            )
    # Table II (and Table I's cross-domain rows of the pairs): per pair and seed.
    for pair in cfg.pairs:
        seeds = cfg.seeds if pair == cfg.main_pair else (first,)
        for seed in seeds:
            so = f"{pair.name}/source-only/s{seed}"
            runs.append(
                Run(
                    so,
                    "source-only",
                    settings(pair, seed, cfg.source_steps),
                    evals=(
                        Eval("target", pair.target),
                        Eval("target-pdc-lite", pair.target, calibration="pdc-lite"),
                        *control(seed),
                        *on_matched(pair, seed),
                    ),
                    tags=("table2", pair.name, "source-only", seed),
                )
            )
            for method in ADAPTING:
                runs.append(
                    Run(
                        f"{pair.name}/{method}/s{seed}",
                        method,
                        settings(pair, seed, cfg.adapt_steps, **adapt_settings(method)),
                        init_from=so,
                        evals=(
                            Eval("target", pair.target, calibration="auto"),
                            *(
                                (
                                    Eval("target-no-calibration", pair.target),
                                    Eval("target-pdc-lite", pair.target, calibration="pdc-lite"),
                                    *control(seed),
                                    *on_matched(pair, seed),
                                )
                                if method == "adaptlps"
                                else ()
                            ),
                        ),
                        tags=("table2", pair.name, method, seed),
                    )
                )
    # Table I: each source dataset trained on its own scans, tested in-domain and on its targets.
    for source in dict.fromkeys(p.source for p in cfg.pairs):
        pair = next(p for p in cfg.pairs if p.source == source)
        runs.append(
            Run(
                f"{source}/raw-source",
                "source-only",
                settings(pair, first, cfg.source_steps, source="source"),
                evals=(
                    Eval(f"on-{source}", source, role="source"),
                    *(Eval(f"on-{p.target}", p.target) for p in cfg.pairs if p.source == source),
                ),
                tags=("table1", source),
            )
        )
    # Table IV: the ablation on the main pair, every seed.
    if cfg.ablation:
        pair = cfg.main_pair
        for seed in cfg.seeds:
            so = f"{pair.name}/source-only/s{seed}"
            runs.append(
                Run(
                    f"{pair.name}/ablation-M1/s{seed}",
                    "source-only",
                    settings(pair, seed, cfg.source_steps, pose_corrected=False),
                    evals=(Eval("target", pair.target),),
                    tags=("table4", "M1", seed),
                )
            )
            runs.append(
                Run(
                    f"{pair.name}/ablation-M3/s{seed}",
                    "adaptlps",
                    settings(
                        pair,
                        seed,
                        cfg.adapt_steps,
                        **{**cfg.adapt, "ms_fsot": False, "pdc_lite": False},
                    ),
                    init_from=so,
                    evals=(
                        Eval("target", pair.target),
                        Eval("target-pdc-lite", pair.target, calibration="pdc-lite"),
                    ),
                    tags=("table4", "M3", seed),
                )
            )
            # M6 with one change each, and M5: the paper's IMN, trained end to end only (no
            # regression of its own; its M3 would equal M2: without an adaptation loss nothing
            # reaches IMN); the target forward run without gradient (target_backward = false: a
            # cheaper step, the adaptation losses moving the network through the source features
            # only; its PQ is what the saving costs); random sampling instead of IAS (M5).
            for kind, tag, change in (
                ("ablation-M6-imn-e2e", "M6-e2e", {"imn_weight": 0.0}),
                ("ablation-M6-nograd", "M6-nograd", {"target_backward": False}),
                ("ablation-M5", "M5", {"ias": False}),
            ):
                runs.append(
                    Run(
                        f"{pair.name}/{kind}/s{seed}",
                        "adaptlps",
                        settings(pair, seed, cfg.adapt_steps, **cfg.adapt, **change),
                        init_from=so,
                        evals=(Eval("target", pair.target, calibration="auto"),),
                        tags=("table4", tag, seed),
                    )
                )
    # Table III: the semantic-only variant in the 13-class space.
    if cfg.semantic_pair is not None:
        pair = cfg.semantic_pair
        so = f"{pair.name}/source-only/s{first}"
        runs.append(
            Run(
                so,
                "source-only",
                settings(pair, first, cfg.source_steps, semantic_only=True, label_space="sem13"),
                evals=(Eval("target", pair.target),),
                tags=("table3", "source-only"),
            )
        )
        for method in ADAPTING:
            runs.append(
                Run(
                    f"{pair.name}/{method}/s{first}",
                    method,
                    settings(pair, first, cfg.adapt_steps, **adapt_settings(method, True)),
                    init_from=so,
                    evals=(Eval("target", pair.target, calibration="auto"),),
                    tags=("table3", method),
                )
            )
    # Breadth first: every table's first-seed runs before any later seed (a fine-tuning run
    # keeps its seed's source-only run before it), so a partial run already reports every table.
    runs.sort(key=lambda run: cfg.seeds.index(run.settings["seed"]))
    return Plan(cfg, tuple(runs))


def train_args(run: Run, runs_dir: Path) -> list[str]:
    """The ``adaptlps-train`` arguments after the shards folder (method, --set ...)."""
    args = ["--method", run.method]
    values = dict(run.settings, out_dir=str(runs_dir / run.name))
    if run.init_from:
        values["init_from"] = str(runs_dir / run.init_from / "best.pt")
    for key, value in values.items():
        args += ["--set", f"{key}={_toml(value)}"]
    return args


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_toml(v) for v in value) + "]"
    return str(value)
