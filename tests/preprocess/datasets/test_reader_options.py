"""Options every reader takes, and how the stages pass them."""

from dataclasses import replace

import pytest

from adaptlps.preprocess.config import DatasetConfig
from adaptlps.preprocess.stages.scans import open_sequence


@pytest.fixture
def tiny(request, tiny_kitti, tiny_nuscenes, tiny_pandaset):
    fmt = request.param
    world = {"semantickitti": tiny_kitti, "nuscenes": tiny_nuscenes, "pandaset": tiny_pandaset}
    return fmt, world[fmt]


def _dataset(fmt, root, **options) -> DatasetConfig:
    sensor = {"semantickitti": "hdl64", "nuscenes": "hdl32", "pandaset": "pandar64"}[fmt]
    return DatasetConfig(name="d", format=fmt, root=root, sensor=sensor, options=options)


@pytest.mark.parametrize("tiny", ["semantickitti", "nuscenes", "pandaset"], indirect=True)
def test_every_reader_takes_the_rings_option(tiny):
    fmt, world = tiny
    seq = {"semantickitti": "00", "pandaset": "001"}.get(fmt) or next(iter(world.scenes))
    with_rings = open_sequence(_dataset(fmt, world.root), seq)[0]
    without = open_sequence(_dataset(fmt, world.root), seq, rings=False)[0]
    assert (with_rings.points == without.points).all()
    if fmt == "semantickitti":  # the one reader for which rings cost (scan unfolding)
        assert without.ring is None
    elif fmt == "nuscenes":  # recorded with every point: given either way
        assert with_rings.ring is not None
        assert (without.ring == with_rings.ring).all()
    else:  # PandaSet records no rings
        assert with_rings.ring is None and without.ring is None


def test_a_dataset_option_rings_false_is_kept_when_a_stage_asks_for_rings(tiny_kitti):
    dataset = _dataset("semantickitti", tiny_kitti.root)
    assert open_sequence(replace(dataset, options={"rings": False}), "00")[0].ring is None


def test_rings_false_skips_unfolding_a_real_semantickitti_scan(real_data):
    root = real_data / "semantickitti"
    seq = sorted(p.name for p in (root / "sequences").iterdir())[0]
    dataset = _dataset("semantickitti", root)
    assert open_sequence(dataset, seq, require_poses=False)[0].ring is not None
    assert open_sequence(dataset, seq, require_poses=False, rings=False)[0].ring is None
