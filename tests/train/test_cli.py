import json

from click.testing import CliRunner

from adaptlps.train.cli import eval_main, train_main

FAST = [
    "--set",
    "model.width=8",
    "--set",
    "model.decoder_width=16",
    "--set",
    "batch_size=2",
    "--set",
    "crop_width=128",
    "--set",
    "epochs=1",
    "--set",
    "steps_per_epoch=2",
    "--set",
    "workers=0",
    "--set",
    "progress=false",
    "--set",
    "optimizer=adam",
    "--set",
    "lr=0.001",
]


def test_train_then_eval_prints_the_table_and_writes_json(shards_dir, tmp_path):
    runner = CliRunner()
    out = tmp_path / "run"
    config = tmp_path / "run.toml"
    config.write_text("seed = 3\n[model]\nhead_width = 8\n")
    result = runner.invoke(
        train_main,
        [
            str(shards_dir),
            "--method",
            "source-only",
            "--config",
            str(config),
            *FAST,
            "--set",
            f"out_dir={out}",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "best source_val/PQ" in result.output and (out / "best.pt").is_file()
    result = runner.invoke(
        eval_main, [str(out / "best.pt"), str(shards_dir), "--json", str(tmp_path / "m.json")]
    )
    assert result.exit_code == 0, result.output
    for row in ("all", "things", "stuff", "PQ-dagger", "car", "driveable_surface"):
        assert row in result.output
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["calibration"] == "none" and data["metrics"]["scans"] == 4
    assert set(data["metrics"]["classes"]) >= {"car", "pedestrian", "manmade"}
    # --json - (or a bare --json): the JSON alone on stdout, no table, no file.
    for flag in (["--json", "-"], ["--json"]):
        result = runner.invoke(eval_main, [str(out / "best.pt"), str(shards_dir), *flag])
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout)["metrics"]["PQ"] == data["metrics"]["PQ"]
    assert not (out / "eval-target-val.json").exists()
    # --set changes post-processing for this evaluation; what the network trained with, never.
    plain = ["--set", "knn=0", "--set", "center_threshold=0.2", "--json", "-"]
    result = runner.invoke(eval_main, [str(out / "best.pt"), str(shards_dir), *plain])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["metrics"]["scans"] == 4
    result = runner.invoke(eval_main, [str(out / "best.pt"), str(shards_dir), "--set", "lr=1"])
    assert result.exit_code == 1 and result.output.count("\n") == 1
    assert "post-processing and evaluation only" in result.output and "not lr" in result.output


def test_errors_are_one_line_and_non_zero(shards_dir, tmp_path):
    runner = CliRunner()
    for args in (
        [str(tmp_path / "missing")],
        [str(shards_dir), "--set", "nope=1"],
        [str(shards_dir), "--set", "select_metric=target_val/PQ"],
    ):
        result = runner.invoke(train_main, args)
        assert result.exit_code == 1
        assert result.output.startswith("error: ") and result.output.count("\n") == 1
    result = runner.invoke(eval_main, [str(tmp_path / "none.pt"), str(shards_dir)])
    assert result.exit_code == 1 and "no checkpoint" in result.output
