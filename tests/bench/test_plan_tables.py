import json
import math
import re
from dataclasses import replace
from pathlib import Path

import pytest

from adaptlps.bench import tables
from adaptlps.bench.plan import load_benchmark, make_plan, train_args
from adaptlps.shared.errors import ConfigError
from adaptlps.train.config import TrainConfig

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def full():
    return make_plan(load_benchmark(REPO / "pipelines.toml"))


@pytest.fixture(scope="module")
def controls(tmp_path_factory):
    # The full plan with a sensor-matched control on every pair (pipelines.toml has the main
    # pair's only, for time).
    base = (REPO / "pipelines.toml").read_text()
    line = next(x for x in base.splitlines() if x.startswith("sensor_matched = { kitti"))
    every = 'kitti-to-pandaset = "kitti-as-pandaset", nuscenes-to-pandaset = "nuscenes-as-pandaset"'
    path = tmp_path_factory.mktemp("controls") / "pipelines.toml"
    path.write_text(base.replace(line, line.replace(" }", f", {every} }}")))
    return make_plan(load_benchmark(path))


def test_the_repository_plan_is_complete_and_ordered(full):
    names = [r.name for r in full.runs]
    assert len(names) == len(set(names))
    for k, run in enumerate(full.runs):
        if run.init_from:
            assert run.init_from in names[:k], run.name  # trained before its user
    # Breadth first: every first-seed run (oracles, Table I, III and IV too) before a later seed.
    seeds = [full.config.seeds.index(r.settings["seed"]) for r in full.runs]
    assert seeds == sorted(seeds) and seeds.count(0) > len(seeds) // 2
    cfg = full.config
    assert [p.name for p in cfg.pairs] == [
        "kitti-to-nuscenes",
        "kitti-to-pandaset",
        "nuscenes-to-pandaset",
    ]
    main = cfg.main_pair.name
    assert len(full.tagged("table2", main, "adaptlps")) == len(cfg.seeds) == 3
    assert len(full.tagged("table2", "kitti-to-pandaset", "adaptlps")) == 1
    assert {r.tags[1] for r in full.tagged("oracle")} == {"nuscenes", "pandaset"}
    assert {r.tags[1] for r in full.tagged("table1")} == {"kitti", "nuscenes"}
    assert len(full.tagged("table4")) == 5 * len(cfg.seeds)
    for run in full.tagged("table4", "M6-e2e"):
        assert run.settings["imn_weight"] == 0.0 and run.init_from.endswith(f"s{run.tags[2]}")
    for run in full.tagged("table4", "M6-nograd"):
        assert run.settings["target_backward"] is False
        assert run.init_from.endswith(f"s{run.tags[2]}")
    assert [r.tags[1] for r in full.tagged("table3")] == ["source-only", "gca", "udabp", "adaptlps"]
    # the published baselines run without AdaptLPS's components
    for run in full.tagged("table2", main, "gca") + full.tagged("table2", main, "udabp"):
        assert run.settings["imn"] is False and run.settings["pdc_lite"] is False
    for run in full.tagged("table3"):
        assert run.settings["semantic_only"] and run.settings["label_space"] == "sem13"
    m1 = full.tagged("table4", "M1")[0]
    assert m1.settings["pose_corrected"] is False
    # The sensor-matched controls: trained as the oracle on the source's scenes as the target's
    # sensor records them, tested on the pair's target.
    matched = {r.tags[1]: r for r in full.tagged("matched")}
    assert set(matched) == set(cfg.sensor_matched) == {"kitti-to-nuscenes"}  # the main pair's
    k2n = matched["kitti-to-nuscenes"]
    assert k2n.name == "kitti-to-nuscenes/sensor-matched" and k2n.method == "oracle"
    assert k2n.settings["target_dataset"] == "kitti-as-nuscenes"
    assert k2n.settings["steps"] == cfg.source_steps and not k2n.init_from
    assert [(e.dataset, e.role) for e in k2n.evals] == [
        ("nuscenes", "target"),
        ("kitti-as-nuscenes", "target"),  # its own validation scans
    ]
    # The first seed's no adaptation and AdaptLPS are tested on the control's scans too.
    for method, seed, want in (("source-only", 0, 1), ("adaptlps", 0, 1), ("source-only", 1, 0)):
        run = full.run(f"kitti-to-nuscenes/{method}/s{seed}")
        assert [e.dataset for e in run.evals].count("kitti-as-nuscenes") == want, run.name
    assert all(e.name != "matched" for e in full.run("kitti-to-nuscenes/gca/s0").evals)
    assert [(p.name, u) for p, u in full.preprocessing()][0] == ("kitti-to-nuscenes", True)


def test_every_run_is_a_valid_train_config(full, tmp_path):
    from adaptlps.train.config import TrainConfig as T

    for run in full.runs:
        args = train_args(run, tmp_path)
        assert args[:2] == ["--method", run.method]
        overrides = [a for a in args[2:] if a != "--set"]
        cfg = T.load(None, [f"method={run.method}", *overrides])
        assert cfg.steps == run.settings["steps"] and cfg.seed == run.settings["seed"]
        if run.init_from:
            assert cfg.init_from == str(tmp_path / run.init_from / "best.pt")
        assert cfg.out_dir == str(tmp_path / run.name)


def test_quick_variant_is_one_pair_one_seed():
    plan = make_plan(load_benchmark(REPO / "pipelines.toml", quick=True))
    assert [p.name for p in plan.config.pairs] == ["kitti-to-nuscenes"]
    assert plan.config.seeds == (0,) and plan.config.semantic_pair is None
    assert plan.config.runs_dir.name == "benchmark-quick"
    assert sum(r.settings["steps"] for r in plan.runs) < sum(
        r.settings["steps"] for r in make_plan(load_benchmark(REPO / "pipelines.toml")).runs
    )


def test_bad_benchmark_tables(tmp_path):
    base = (REPO / "pipelines.toml").read_text()
    bad = tmp_path / "p.toml"
    bad.write_text(base.replace('main_pair = "kitti-to-nuscenes"', 'main_pair = "kitti-to-mars"'))
    with pytest.raises(ConfigError, match="kitti-to-mars.*not a \\[pairs\\] entry"):
        load_benchmark(bad)
    bad.write_text(base.replace("ablation = true", "ablations = true"))
    with pytest.raises(ConfigError, match="unknown key.*ablations"):
        load_benchmark(bad)
    bad.write_text(re.sub(r"(?m)^adapt_steps = \d+", "adapt_steps = 0", base, count=1))
    with pytest.raises(ConfigError, match="adapt_steps must be at least 1"):
        load_benchmark(bad)
    bad.write_text("[run]\n")
    with pytest.raises(ConfigError, match="no \\[benchmark\\] table"):
        load_benchmark(bad)
    # sensor_matched: a benchmark pair, a [datasets] entry, recorded by the target's sensor.
    line = next(x for x in base.splitlines() if x.startswith("sensor_matched = { kitti"))
    for entry, match in (
        ('kitti-to-mars = "kitti-as-pandaset"', "sensor_matched.kitti-to-mars: not one of"),
        ('kitti-to-pandaset = "kitti-as-mars"', "'kitti-as-mars' is not a \\[datasets\\]"),
        ('kitti-to-pandaset = "kitti-as-nuscenes"', "records with sensor 'hdl32'.*pandar64"),
    ):
        bad.write_text(base.replace(line, f"sensor_matched = {{ {entry} }}"))
        with pytest.raises(ConfigError, match=match):
            load_benchmark(bad)


def test_mean_std_format_and_gap_closed():
    assert tables.fmt([0.1234]) == "12.3"
    assert tables.fmt([0.1, 0.2, 0.3]) == "20.0 ± 10.0"
    assert tables.fmt([math.nan, None]) == "n/a"
    assert tables.gap_closed(0.3, 0.1, 0.5) == pytest.approx(0.5)
    assert tables.gap_closed(0.05, 0.1, 0.5) == pytest.approx(-0.125)  # worse than nothing
    assert math.isnan(tables.gap_closed(0.3, 0.5, 0.5))  # no gap to close


def _fake_lookup(plan, pq):
    # Every evaluation of a run of method m gets PQ pq[m]; others are missing.
    def lookup(run, ev):
        r = plan.run(run) if any(x.name == run for x in plan.runs) else None
        if r is None:
            return None
        key = r.tags[2] if r.tags[0] == "table2" else r.tags[0]
        if key not in pq:
            return None
        return {k: pq[key] for k in tables.PANOPTIC} | {"classes": {}}

    return lookup


def test_table2_and_verdict_from_a_fake_run(controls):
    from adaptlps.bench.report import _verdict

    pq = {"source-only": 0.10, "gca": 0.20, "udabp": 0.15, "adaptlps": 0.30, "oracle": 0.50}
    pq["matched"] = 0.40  # the source's scenes recorded by the target's sensor
    lookup = _fake_lookup(controls, pq)
    text = tables.table2(controls, lookup, "kitti-to-nuscenes")
    rows = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()}
    # gap closed, then the sensor's gap closed: (0.3 - 0.1) / (0.4 - 0.1)
    assert rows["AdaptLPS"].endswith("50% | 67% |") and rows["GCA"].endswith("25% | 33% |")
    assert rows[tables.MATCHED_LABEL].endswith("| 75% |  |")  # 0.3 of the 0.4 gap is the sensor's
    assert "10.0 ± 0.0" in rows["No adaptation"]  # three seeds
    assert text.splitlines()[0].endswith("gap closed | sensor gap closed |")
    verdict = " ".join(_verdict(controls, lookup))
    assert "closes more of the gap" in verdict and "**It does not**" not in verdict
    assert (
        "the sensor is 75% of the gap" in verdict and "closes 67% of the sensor's part" in verdict
    )
    parts = tables.gap_parts(controls, lookup)["kitti-to-pandaset"]
    assert parts["sensor share"] == pytest.approx(0.75) and parts["gca"] == pytest.approx(0.2)
    # Without the control (the quick variant's plan), no such row, column or line.
    quick = make_plan(load_benchmark(REPO / "pipelines.toml", quick=True))
    plain = tables.table2(quick, _fake_lookup(quick, pq), "kitti-to-nuscenes")
    assert tables.MATCHED_LABEL not in plain and "sensor gap" not in plain
    assert "sensor" not in " ".join(_verdict(quick, _fake_lookup(quick, pq)))
    worse = _fake_lookup(controls, dict(pq, adaptlps=0.12))
    assert "**It does not** on: kitti-to-nuscenes" in " ".join(_verdict(controls, worse))
    none = tables.table2(controls, lambda run, ev: None, "kitti-to-pandaset")
    assert "n/a" in none


def test_table4_marks_the_components(full):
    text = tables.table4(full, lambda run, ev: None)
    lines = text.splitlines()
    assert lines[2].startswith("| M1 |  |  |  |  |  |")
    assert lines[5].startswith("| M4 | ✓ | ✓ | ✓ |  |  |")  # M3 after PDC-Lite, whatever the regime
    # pipelines.toml's adapting runs are not calibrated (target_bn = "source")
    assert not full.config.adapt_calibrates
    assert lines[-3].startswith("| M6 | ✓ | ✓ |  | ✓ | ✓ |")
    assert lines[-2].startswith("| M6, IMN end to end | ✓ | ✓ |  | ✓ | ✓ |")
    assert lines[-1].startswith("| M6, target forward without gradient | ✓ | ✓ |  | ✓ | ✓ |")
    calibrated = replace(
        full, config=replace(full.config, adapt={**full.config.adapt, "pdc_lite": True})
    )
    lines = tables.table4(calibrated, lambda run, ev: None).splitlines()
    assert lines[-3].startswith("| M6 | ✓ | ✓ | ✓ | ✓ | ✓ |")


def test_settings_keys_are_train_config_fields(full):
    fields = set(TrainConfig.__dataclass_fields__)
    for run in full.runs:
        assert set(run.settings) <= fields, run.name


def test_fine_tuning_runs_get_the_adapt_settings(full):
    for run in full.runs:
        tuned = bool(run.init_from)
        # every run takes [benchmark.train] (SGD from scratch); fine-tuning adds
        # [benchmark.adapt] on top (AdamW at 5e-4)
        assert run.settings.get("optimizer") == ("adamw" if tuned else "sgd"), run.name
        assert (run.settings.get("lr") == 5e-4) == tuned, run.name


def test_pdc_lite_effect_and_its_section(full, tmp_path):
    from adaptlps.bench.report import _pdc_lite_section

    def lookup(run, ev):
        # PDC-Lite helps every no-adaptation model and hurts every AdaptLPS model.
        pq = {"target": 0.10, "target-pdc-lite": 0.20, "target-no-calibration": 0.40}
        if ev not in pq or not run.startswith(("kitti-to", "nuscenes-to")):
            return None
        if "/adaptlps/" in run and ev == "target-pdc-lite":
            return {"PQ": 0.30}
        return {"PQ": pq[ev]}

    effect = tables.pdc_lite_effect(full, lookup)
    assert effect["kitti-to-nuscenes"]["no adaptation"] == pytest.approx((0.10, 0.20))
    assert effect["kitti-to-nuscenes"]["adaptlps"] == pytest.approx((0.40, 0.30))
    assert _pdc_lite_section(full, lookup, tmp_path) == []  # no stores: no section


def test_pdc_lite_control_is_planned_and_reported(full, tmp_path, monkeypatch):
    from adaptlps.bench import report

    first = full.config.seeds[0]
    for run in full.runs:
        controls = [e for e in run.evals if e.role == "virtual"]
        seed = run.tags[3] if run.tags and run.tags[0] == "table2" else None
        if seed == first and run.method in ("source-only", "adaptlps"):
            assert [(e.name, e.calibration) for e in controls] == [
                ("virtual", "none"),
                ("virtual-pdc-lite", "pdc-lite"),
            ], run.name
        else:
            assert controls == [], run.name
    stats = {"returns": 0.5, "range_m": 10.0, "z_m": -1.0, "intensity": 0.2}
    monkeypatch.setattr(report, "input_statistics", lambda path: stats)

    def section(control_move):
        def lookup(run, ev):
            pq = {"target": 0.1, "target-pdc-lite": 0.2, "target-no-calibration": 0.1}
            pq |= {"virtual": 0.35, "virtual-pdc-lite": 0.35 + control_move}
            return {"PQ": pq[ev]} if ev in pq else None

        return "\n".join(report._pdc_lite_section(full, lookup, tmp_path))

    text = section(-0.004)
    assert "| 35.0 -> 34.6 | 35.0 -> 34.6 |" in text
    assert "at most 0.4 points: the recalibration itself changes next to nothing" in text
    assert "more than the recalibration should" in section(0.03)


def test_pdc_lite_taken_apart_from_its_benchmark(tmp_path):
    from adaptlps.bench.report import _pdc_lite_parts

    runs = tmp_path / "runs"
    assert _pdc_lite_parts(runs) == []  # not measured: nothing said

    def entry(name, ratio, none, pdc, mean_only, var_only, near):
        pq = dict(
            zip(
                ("none", "pdc-lite", "pdc-lite mean only", "pdc-lite variance only",
                 "pdc-lite without far returns"),
                (none, pdc, mean_only, var_only, near),
                strict=True,
            )
        )  # fmt: skip
        return {
            "checkpoint": f"reports/runs/{name}/best.pt",
            "variance_ratio": {"median": ratio, "min": ratio / 2, "max": ratio * 2},
            "mean_shift_median": 0.1,
            "far_quantile": 0.99,
            "far_cut": 3.5,
            "far_share_of_target_returns": 0.035,
            "pq": {k: {"PQ": v / 100} for k, v in pq.items()},
        }

    (runs / "extra").mkdir(parents=True)
    (runs / "extra" / "pdc_lite.json").write_text(
        json.dumps(
            [
                entry("a-to-b/source-only/s0", 1.76, 25.4, 11.1, 23.5, 11.8, 27.8),
                entry("a-to-b/adaptlps/s0", 1.0, 26.1, 25.9, 25.8, 25.8, 17.8),
            ]
        )
    )
    text = "\n".join(_pdc_lite_parts(runs))
    assert "| `a-to-b/source-only/s0` | 1.76 [0.88, 3.52] | 0.10 | 3.5% | 25.4 | 11.1 |" in text
    assert "99th range percentile" in text
    assert "is 1.00-1.00 for the AdaptLPS models and 1.76-1.76 for the others" in text
    assert (
        "variance alone lowers PQ by 1 or more below no calibration on: `a-to-b/source-only/s0`."
        in text
    )
    assert "raises PQ over PDC-Lite's by 1 or more on: `a-to-b/source-only/s0`;" in text
    assert "lowers it by 1 or more on: `a-to-b/adaptlps/s0`." in text


def test_calibration_timings_read_the_runs_own_evaluations(full, tmp_path):
    # The timing table's "none" and "pdc-lite" rows are the AdaptLPS run's own evaluations
    # (the runner no longer repeats them); only PDC comes from the extra measurement.
    from adaptlps.bench.report import _calibration_times, calibration_evaluations

    cfg = full.config
    name = f"{cfg.main_pair.name}/adaptlps/s{cfg.seeds[0]}"
    run_dir = tmp_path / name
    run_dir.mkdir(parents=True)
    (tmp_path / "extra").mkdir()
    assert calibration_evaluations(full, tmp_path) == {}
    assert _calibration_times(full, tmp_path, {}) == []

    def write(path, calibration, pq):
        path.write_text(json.dumps({"calibration": calibration, "metrics": {"PQ": pq}}))

    write(run_dir / "eval-target.json", "pdc-lite", 0.204)
    write(run_dir / "eval-target-no-calibration.json", "none", 0.203)
    write(run_dir / "eval-virtual-pdc-lite.json", "pdc-lite", 0.9)  # the control: not a row
    write(tmp_path / "extra" / "calibration-pdc.json", "pdc", 0.202)
    write(tmp_path / "extra" / "calibration-none.json", "none", 0.5)  # stale: the run's wins
    own = calibration_evaluations(full, tmp_path)
    assert {c: key for c, (_m, key) in own.items()} == {
        "pdc-lite": f"eval/{name}/target",
        "none": f"eval/{name}/target-no-calibration",
    }
    timings = {
        f"eval/{name}/target": {"seconds": 12.4},
        f"eval/{name}/target-no-calibration": {"seconds": 5.1},
        "extra/calibration-none": {"seconds": 99.0},
        "extra/calibration-pdc": {"seconds": 70.3},
    }
    rows = _calibration_times(full, tmp_path, timings)
    assert rows[2:] == [
        "| none | 20.3 | 5.1 s |  |",
        "| pdc-lite | 20.4 | 12.4 s | 7.3 s |",
        "| pdc | 20.2 | 70.3 s | 65.2 s |",
    ]


def test_slow_epochs_are_found_and_their_excess_counted(full, tmp_path):
    from adaptlps.bench.report import _load_note, slowed_runs

    def write(name, epochs):  # (steps in the epoch, seconds)
        d = tmp_path / name
        d.mkdir(parents=True)
        step, lines = 0, []
        for n, t in epochs:
            step += n
            lines.append(json.dumps({"epoch": len(lines) + 1, "step": step, "time_s": t}))
        (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")

    cfg = full.config
    quiet = f"{cfg.main_pair.name}/source-only/s{cfg.seeds[0]}"
    write(quiet, [(200, 40.0), (200, 44.0), (200, 41.0), (100, 21.0)])
    assert slowed_runs(full, tmp_path) == {}
    assert "no sign of other work" in _load_note(full, tmp_path)
    busy = next(r.name for r in full.runs if r.name.endswith("/oracle"))
    # median pace 0.2 s a step: the 300 s epoch is slow (260 s beyond it), 25 s for 100 steps
    # (1.25x) is not
    write(busy, [(200, 40.0), (200, 300.0), (200, 40.0), (100, 25.0), (100, 20.0)])
    assert slowed_runs(full, tmp_path) == {busy: pytest.approx(260.0)}
    assert f"add about 4.3 min of it, in `{busy}`" in _load_note(full, tmp_path)
    write("kitti-to-nuscenes/gca/s0", [(200, 900.0)])  # one epoch: not judged
    assert list(slowed_runs(full, tmp_path)) == [busy]


def test_the_gap_taken_apart(controls):
    first = {
        ("kitti-to-nuscenes/source-only/s0", "matched"): 0.05,
        ("kitti-to-nuscenes/adaptlps/s0", "matched"): 0.35,
        ("kitti-to-nuscenes/sensor-matched", "matched"): 0.45,
        ("kitti-to-nuscenes/source-only/s0", "target"): 0.07,
        ("kitti-to-nuscenes/adaptlps/s0", "target-no-calibration"): 0.20,
        ("kitti-to-nuscenes/sensor-matched", "target"): 0.33,
        ("nuscenes/oracle", "target"): 0.52,
    }

    def lookup(run, ev):
        v = first.get((run, ev))
        return None if v is None else {"PQ": v}

    text = tables.gap_apart(controls, lookup)
    row = next(line for line in text.splitlines() if line.startswith("| kitti-to-nuscenes"))
    # on the source's scenes (0.35 - 0.05) / (0.45 - 0.05); the sensor's share of the target's
    # gap (0.33 - 0.07) / (0.52 - 0.07)
    assert row == "| kitti-to-nuscenes | 5.0 | 35.0 | 45.0 | 75% | 7.0 | 20.0 | 33.0 | 52.0 | 58% |"
    other = next(line for line in text.splitlines() if line.startswith("| kitti-to-pandaset"))
    assert other.count("n/a") == 9
    quick = make_plan(load_benchmark(REPO / "pipelines.toml", quick=True))
    assert tables.gap_apart(quick, lookup) == ""


def test_the_classes_a_source_cannot_label_are_named(controls):
    from adaptlps.bench.report import _unlabelled_classes

    missing = _unlabelled_classes(controls)
    want = ["barrier", "construction_vehicle", "traffic_cone", "trailer"]
    assert missing["kitti-to-nuscenes"] == want == missing["kitti-to-pandaset"]
    assert "nuscenes-to-pandaset" not in missing  # nuScenes labels every class
