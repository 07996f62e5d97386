"""scripts/demo-data.sh regenerates a dataset when the generator's code or its arguments change."""

import os
import shutil
import stat
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _tree(tmp_path: Path) -> tuple[Path, dict]:
    root = tmp_path / "repo"
    (root / "scripts").mkdir(parents=True)
    shutil.copy(REPO / "scripts" / "demo-data.sh", root / "scripts" / "demo-data.sh")
    for name in ("preprocess/synth/world.py", "shared/sensors.py", "shared/labels.py"):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text("# v1\n")
    # A stand-in generator: records its call and makes the dataset folder.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    synth = bin_dir / "adaptlps-synth"
    synth.write_text(f'#!/usr/bin/env bash\nmkdir -p "$1"\necho "$@" >> {tmp_path / "calls"}\n')
    synth.chmod(synth.stat().st_mode | stat.S_IXUSR)
    env = dict(os.environ, BIN=str(bin_dir), DEMO_DIR=str(tmp_path / "demo"))
    return root, env


def _run(root: Path, env: dict, **extra) -> list[str]:
    out = subprocess.run(
        ["bash", str(root / "scripts" / "demo-data.sh")],
        env={**env, **extra},
        capture_output=True,
        text=True,
        check=True,
    )
    return [line for line in out.stdout.splitlines() if "wrote" in line]


def test_a_changed_world_or_scale_is_regenerated_and_an_unchanged_one_reused(tmp_path):
    root, env = _tree(tmp_path)
    assert len(_run(root, env)) == 3  # kitti, nuscenes, pandaset
    assert _run(root, env) == []  # up to date
    (root / "preprocess/synth/world.py").write_text("# v2\n")
    assert len(_run(root, env)) == 3  # the world's code changed
    assert _run(root, env) == []
    assert len(_run(root, env, DEMO_SCALE="2")) == 3  # other arguments
    assert len((tmp_path / "calls").read_text().splitlines()) == 9
