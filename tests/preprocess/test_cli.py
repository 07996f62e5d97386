"""The command surface of ``adaptlps-preprocess``: deprecated names, warnings, ``--json``."""

from click.testing import CliRunner

from adaptlps.preprocess.cli import main


def test_run_is_a_hidden_deprecated_alias_of_virtual_scans(tmp_path):
    runner = CliRunner()
    listed = runner.invoke(main, ["--help"]).output
    assert "virtual-scans" in listed and " run " not in listed
    result = runner.invoke(main, ["run", "--config", str(tmp_path / "none.toml"), "ab"])
    assert "deprecated" in result.stderr and "virtual-scans --pair NAME" in result.stderr
    assert result.exit_code == 1 and "configuration file not found" in result.output


def test_deprecated_keys_print_one_warning_line_each(tmp_path):
    config = tmp_path / "pipelines.toml"
    config.write_text('[run]\ncache_dir = "c"\nchunk_scans = 4\n[pose]\ntarget_height_m = 1.8\n')
    (tmp_path / "c").mkdir()
    result = CliRunner().invoke(main, ["clean-cache", "--config", str(config)])
    assert result.exit_code == 0, result.output
    warnings = [ln for ln in result.stderr.splitlines() if ln.startswith("warning: ")]
    assert len(warnings) == 2 and "chunk_scans is deprecated; call it part_scans" in warnings[0]
    assert "corrected_height_m" in warnings[1] and str(config) in warnings[1]
    assert "removed" in result.stdout and str(tmp_path / "c") in result.stdout
