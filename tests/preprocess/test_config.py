from pathlib import Path

import pytest

from adaptlps.preprocess.cache import canonical
from adaptlps.preprocess.config import (
    FORMATS,
    LABEL_SPACES,
    PoseConfig,
    load_config,
    parse_config,
)
from adaptlps.preprocess.datasets import READERS
from adaptlps.shared import labels
from adaptlps.shared.config import ConfigDeprecationWarning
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


def test_errors_name_the_file(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('[run]\nworkers = "many"\n')
    with pytest.raises(ConfigError, match=r"p\.toml: \[run\] workers must be an integer"):
        load_config(path)
    pair = {"source": "a", "target": "b", "raycast": {"surfel_scale": "x"}}
    with pytest.raises(ConfigError, match=r"p\.toml: \[pairs\.ab\.raycast\] surfel_scale"):
        parse_config(with_(pairs={"ab": pair}), path)


def test_renamed_keys_keep_their_old_names_with_a_warning():
    old = with_(run={"chunk_scans": 7}, pose={"target_height_m": 1.9})
    with pytest.warns(ConfigDeprecationWarning) as caught:
        cfg = parse_config(old)
    messages = " | ".join(str(w.message) for w in caught)
    assert "[run] chunk_scans is deprecated; call it part_scans" in messages
    assert "[pose] target_height_m is deprecated; call it corrected_height_m" in messages
    assert cfg.run.part_scans == 7 and cfg.stages.pose.corrected_height_m == 1.9
    new = parse_config(with_(run={"part_scans": 7}, pose={"corrected_height_m": 1.9}))
    assert new.run == cfg.run and new.stages == cfg.stages
    # The raycast stage's target_height_m (the virtual sensor's mount height) is not renamed.
    assert parse_config(with_(raycast={"target_height_m": 1.6})).stages.raycast.target_height_m
    with pytest.raises(ConfigError, match="old name"):
        parse_config(with_(run={"chunk_scans": 7, "part_scans": 7}))
    with pytest.warns(DeprecationWarning):  # code that reads the old attribute still works
        assert cfg.run.chunk_scans == 7 and cfg.stages.pose.target_height_m == 1.9


def test_the_renamed_pose_height_keeps_its_cache_key():
    # corrected_height_m is serialised as target_height_m: the pose key (and every key
    # downstream of it) and the stores' parameters attrs stay as they were.
    pose = canonical(PoseConfig(corrected_height_m=1.8))
    assert '"target_height_m":1.8' in pose and "corrected_height_m" not in pose


def test_formats_and_label_spaces_come_from_their_registries():
    assert FORMATS == tuple(READERS) and LABEL_SPACES == tuple(labels.LABEL_SPACES)
    data = with_(datasets={"a": {"format": "kitti", "root": "x", "sensor": "hdl64"}})
    with pytest.raises(ConfigError, match=r"format must be one of \['semantickitti', 'nuscenes'"):
        parse_config({k: v for k, v in data.items() if k not in ("pairs", "default_pair")})
