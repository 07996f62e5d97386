from pathlib import Path

import pytest

from adaptlps.preprocess.config import load_config, parse_config
from adaptlps.shared.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]

BASE = {
    "datasets": {
        "a": {
            "format": "semantickitti",
            "root": "x",
            "sensor": "hdl64",
            "split": {"train": ["00"]},
        },
        "b": {"format": "nuscenes", "root": "y", "sensor": "hdl32"},
    },
    "pairs": {"ab": {"source": "a", "target": "b"}},
    "default_pair": "ab",
}


def with_(**changes):
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    data.update(changes)
    return data


def test_repo_pipelines_toml_parses():
    cfg = load_config(REPO / "pipelines.toml")
    pair = cfg.pair()
    assert (pair.source, pair.target) == ("kitti", "nuscenes")
    assert cfg.dataset("nuscenes").sensor.height == 32
    # Relative roots are anchored at the file's folder.
    assert cfg.dataset("kitti").root == REPO / "data/demo/kitti"
    assert "vlp16" in cfg.sensors


def test_defaults_and_overrides():
    cfg = parse_config(
        with_(
            map={"voxel_m": 0.2},
            pairs={"ab": {"source": "a", "target": "b", "raycast": {"surfel_scale": 0.9}}},
        )
    )
    assert cfg.stages.map.voxel_m == 0.2
    assert cfg.pair("ab").stages.raycast.surfel_scale == 0.9
    assert cfg.pair("ab").stages.map.voxel_m == 0.2  # pair tables start from the global ones
    assert cfg.stages.raycast.surfel_scale != 0.9


@pytest.mark.parametrize(
    "data, message",
    [
        (with_(bogus=1), "unknown top-level"),
        (with_(map={"voxel": 0.1}), "unknown key"),
        (with_(map={"voxel_m": -1}), "positive"),
        (with_(map={"voxel_m": "big"}), "voxel_m"),
        (with_(raycast={"backend": "optix"}), "backend"),
        (with_(raycast={"surfel_min_m": 0.5, "surfel_max_m": 0.2}), "surfel_min_m"),
        (with_(map={"voxel_m": 1.0}, raycast={"surfel_max_m": 0.2}), "smallest surfel"),
        (with_(pairs={"aa": {"source": "a", "target": "a"}}, default_pair="aa"), "same dataset"),
        (with_(pairs={"ax": {"source": "a", "target": "x"}}, default_pair="ax"), "not a dataset"),
        (with_(default_pair="zz"), "default_pair"),
        (
            with_(
                datasets={
                    "a": {
                        "format": "semantickitti",
                        "root": "x",
                        "sensor": "hdl64",
                        "split": {"train": ["00"], "val": ["00"]},
                    }
                },
                pairs={},
                default_pair=None,
            ),
            "both",
        ),
        (
            with_(
                datasets={"a": {"format": "kitti", "root": "x", "sensor": "hdl64"}},
                pairs={},
                default_pair=None,
            ),
            "format",
        ),
        (
            with_(
                datasets={"a": {"format": "semantickitti", "root": "x", "sensor": "nope"}},
                pairs={},
                default_pair=None,
            ),
            "sensor",
        ),
        (
            with_(datasets={"a": {"root": "x", "sensor": "hdl64"}}, pairs={}, default_pair=None),
            "needs 'format'",
        ),
        (with_(sensors={"s0": {"beams": 0, "fov_up_deg": 1, "fov_down_deg": -1}}), "no beams"),
        (with_(sensors={"s0": {"elevations_deg": []}}), "no beams"),
        (with_(shards={"uncorrected": 1}), "uncorrected"),
    ],
)
def test_bad_configs_raise_config_error(data, message):
    with pytest.raises(ConfigError, match=message):
        parse_config({k: v for k, v in data.items() if v is not None})


def test_dataset_with_no_beam_sensor_names_the_dataset():
    data = with_(sensors={"flat": {"beams": 0, "fov_up_deg": 1, "fov_down_deg": -1}})
    data["datasets"]["a"] = dict(BASE["datasets"]["a"], sensor="flat")
    with pytest.raises(ConfigError, match="no beams"):
        parse_config(data)


def test_unknown_dataset_and_pair_lookups():
    cfg = parse_config(BASE)
    with pytest.raises(ConfigError, match="unknown dataset 'zz'"):
        cfg.dataset("zz")
    with pytest.raises(ConfigError, match="unknown pair"):
        cfg.pair("zz")
    assert cfg.pair_for("b", "a").name == "b-to-a"


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
