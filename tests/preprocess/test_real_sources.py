"""The whole pipeline on the real fixtures (../shared/data/real) as sources: PandaSet and KITTI.

The real SemanticKITTI scans come without poses.txt/calib.txt, so the test copies them into
tmp_path with identity poses (one scan per sequence: 00 train, 08 val, the official split). Each
real dataset is the other's target, so both are read as sources and as targets.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.runner import Pipeline
from adaptlps.shared.store import find_shards, open_shards

REAL = Path(__file__).parents[2].parent / "shared" / "data" / "real"
IDENTITY = " ".join(["1 0 0 0", "0 1 0 0", "0 0 1 0"])


@pytest.fixture(scope="module")
def real_roots(tmp_path_factory) -> dict[str, Path]:
    if not REAL.is_dir():
        pytest.skip(f"real sample data not found at {REAL}")
    root = tmp_path_factory.mktemp("real")
    kitti = root / "semantickitti"
    shutil.copytree(REAL / "semantickitti", kitti)
    for seq in ("00", "08"):
        (kitti / "sequences" / seq / "poses.txt").write_text(IDENTITY + "\n")
        (kitti / "sequences" / seq / "calib.txt").write_text(f"Tr: {IDENTITY}\n")
    return {"kitti": kitti, "pandaset": REAL / "pandaset"}


def _config(out: Path, roots: dict[str, Path]) -> Path:
    # No `split`: the readers' official splits (KITTI 00 train / 08 val; PandaSet 002 train).
    text = f"""
default_pair = "pandaset-to-kitti"
[run]
cache_dir = "{out / "cache"}"
shards_dir = "{out / "shards"}"
workers = 1
part_scans = 1
[datasets.kitti]
format = "semantickitti"
root = "{roots["kitti"]}"
sensor = "hdl64"
[datasets.pandaset]
format = "pandaset"
root = "{roots["pandaset"]}"
sensor = "pandar64"
[pairs.pandaset-to-kitti]
source = "pandaset"
target = "kitti"
[pairs.kitti-to-pandaset]
source = "kitti"
target = "pandaset"
[map]
voxel_m = 0.2
[raycast]
return_model = "off"
"""
    path = out / "pipelines.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def real_run(tmp_path_factory, real_roots):
    out = tmp_path_factory.mktemp("real-run")
    cfg = load_config(_config(out, real_roots))
    # A Pipeline per pair: its report is the pipeline's.
    reports = {
        name: Pipeline(cfg, progress=False).virtual_scans(cfg.pair(name)) for name in cfg.pairs
    }
    return out, reports


def test_official_splits_of_the_real_copies(real_run):
    out, _ = real_run
    cfg = load_config(out / "pipelines.toml")
    p = Pipeline(cfg, progress=False)
    assert p.sequences(cfg.dataset("kitti")) == {"train": ["00"], "val": ["08"]}
    assert p.sequences(cfg.dataset("pandaset")) == {"train": ["002"]}


def test_pandaset_source_through_every_stage(real_run):
    out, reports = real_run
    infos = {(i.role, i.attrs["dataset"], i.split): i for i in find_shards(out / "shards")}
    v = infos["virtual", "pandaset", "train"]
    assert v.n_scans == 2 and v.attrs["target_dataset"] == "kitti"
    group, _ = open_shards(v.path)
    img, mask, sem = group["range_image"][:], group["mask"][:], group["semantic"][:]
    assert img.shape == (2, 5, 64, 1024)
    # The virtual HDL-64E, mounted at the height estimated from the real KITTI scans (1.74-1.76 m
    # above the road), is filled where the two-frame PandaSet map reaches (~40 %).
    assert reports["pandaset-to-kitti"].mounting["height_m"] == pytest.approx(1.75, abs=0.05)
    assert mask.mean() > 0.3
    road = (sem == 11) & mask
    assert road.sum() > 1000 and np.median(img[:, 3][road]) == pytest.approx(-1.75, abs=0.05)
    # PandaSet's pose stage: every scan's own road plane is plausible (none fall back) now that
    # the points are seen from the optical centre, ~1.8 m above the road.
    s = infos["source", "pandaset", "train"]
    sg, _ = open_shards(s.path)
    smask = sg["mask"][:]
    assert sg["range_image"].shape == (2, 5, 64, 1024)
    # Rows from the optical centre: every Pandar64 row holds returns, the top 6 rows only a few.
    per_row = smask.sum(axis=(0, 2))
    assert (per_row > 0).all() and per_row[:6].sum() / per_row.sum() < 0.2


def test_kitti_source_through_every_stage(real_run):
    out, reports = real_run
    infos = {(i.role, i.attrs["dataset"], i.split): i for i in find_shards(out / "shards")}
    for split in ("train", "val"):
        v = infos["virtual", "kitti", split]
        assert v.n_scans == 1 and v.attrs["target_dataset"] == "pandaset"
        group, _ = open_shards(v.path)
        assert group["range_image"].shape == (1, 5, 64, 1024) and group["mask"][:].mean() > 0.3
    # The target's mounting comes from the real PandaSet scans, seen from the optical centre.
    assert reports["kitti-to-pandaset"].mounting["height_m"] == pytest.approx(1.8, abs=0.1)
    # KITTI source rows come from scan unfolding: the 64 x 1024 image is ~91 % filled.
    s = infos["source", "kitti", "train"]
    sg, _ = open_shards(s.path)
    assert sg["mask"][:].mean() == pytest.approx(0.91, abs=0.02)
