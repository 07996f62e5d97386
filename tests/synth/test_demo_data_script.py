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


def _run(root: Path, env: dict, *args: str, **extra) -> list[str]:
    out = subprocess.run(
        ["bash", str(root / "scripts" / "demo-data.sh"), *args],
        env={**env, **extra},
        capture_output=True,
        text=True,
        check=True,
    )
    return [line for line in out.stdout.splitlines() if "wrote" in line]


def _refused(root: Path, env: dict, *args: str) -> str:
    # The script's stderr for arguments it must refuse (exit status 2).
    out = subprocess.run(
        ["bash", str(root / "scripts" / "demo-data.sh"), *args],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2, out
    return out.stderr


def test_a_changed_world_or_scale_is_regenerated_and_an_unchanged_one_reused(tmp_path):
    root, env = _tree(tmp_path)
    assert len(_run(root, env)) == 3  # kitti, nuscenes, pandaset
    assert _run(root, env) == []  # up to date
    (root / "preprocess/synth/world.py").write_text("# v2\n")
    assert len(_run(root, env)) == 3  # the world's code changed
    assert _run(root, env) == []
    assert len(_run(root, env, DEMO_SCALE="2")) == 3  # other arguments
    assert len((tmp_path / "calls").read_text().splitlines()) == 9


def test_the_sensor_matched_controls_are_generated_only_when_asked(tmp_path):
    root, env = _tree(tmp_path)
    assert len(_run(root, env)) == 3
    wrote = _run(root, env, "--sensor-matched")
    assert sorted(line.split("/")[-1] for line in wrote) == [  # the first two in parallel
        "kitti-as-nuscenes",
        "kitti-as-pandaset",
        "nuscenes-as-pandaset",
    ]
    calls = {
        c.split()[0].split("/")[-1]: c.split()
        for c in (tmp_path / "calls").read_text().splitlines()
    }

    def arg(name, key):
        return calls[name][calls[name].index(key) + 1]

    # The source's style, seed, frames and format (so its classes); the target's sensor.
    for matched, source, target in (
        ("kitti-as-nuscenes", "kitti", "nuscenes"),
        ("kitti-as-pandaset", "kitti", "pandaset"),
        ("nuscenes-as-pandaset", "nuscenes", "pandaset"),
    ):
        for key in ("--style", "--seed", "--frames", "--sequences", "--format"):
            assert arg(matched, key) == arg(source, key), (matched, key)
        assert arg(matched, "--sensor") == arg(target, "--sensor") != arg(source, "--sensor")
    assert _run(root, env, "--sensor-matched") == []  # up to date
    assert "unknown argument --sensor-matchd" in _refused(root, env, "--sensor-matchd")


def test_a_sensor_matched_world_is_its_sources(tmp_path):
    # The same seed, style and format recorded by another sensor: the same world along the same
    # trajectory (nuscenes's recorded by the PandaSet sensor).
    import numpy as np
    import zarr

    from adaptlps.preprocess.synth.api import generate_dataset

    kw = dict(style="urban", format="nuscenes", sequences=1, frames=2, seed=2)
    generate_dataset(tmp_path / "n", sensor="hdl32", **kw)
    generate_dataset(tmp_path / "p", sensor="pandar64", **kw)
    n = zarr.open_group(str(tmp_path / "n" / "groundtruth.zarr"), mode="r")
    p = zarr.open_group(str(tmp_path / "p" / "groundtruth.zarr"), mode="r")
    np.testing.assert_array_equal(n["T_world_ego"][:], p["T_world_ego"][:])
    for name in ("range", "semantic", "instance"):  # the third sensor sees the same world
        np.testing.assert_array_equal(n[f"hdl64/ideal/{name}"][:], p[f"hdl64/ideal/{name}"][:])
    assert n["hdl64/ideal/mask"][:].mean() > 0.5


def test_the_sensor_matched_controls_named_are_the_only_ones_generated(tmp_path):
    root, env = _tree(tmp_path)
    wrote = _run(root, env, "--sensor-matched=kitti-as-nuscenes,nuscenes-as-pandaset")
    names = sorted(line.split("/")[-1] for line in wrote)
    assert names == ["kitti", "kitti-as-nuscenes", "nuscenes", "nuscenes-as-pandaset", "pandaset"]
    assert "unknown sensor-matched control kitti-as-kitti" in _refused(
        root, env, "--sensor-matched=kitti-as-kitti"
    )


def test_the_worlds_named_are_the_only_ones_generated(tmp_path):
    root, env = _tree(tmp_path)
    wrote = _run(root, env, "kitti", "nuscenes")  # make demo's pair
    assert sorted(line.split("/")[-1] for line in wrote) == ["kitti", "nuscenes"]
    assert [line.split("/")[-1] for line in _run(root, env)] == ["pandaset"]  # the rest
    assert _run(root, env, "pandaset") == []
    assert "unknown argument semantickitti" in _refused(root, env, "semantickitti")
