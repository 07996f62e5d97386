import numpy as np
import pytest
import zarr

from adaptlps.preprocess.cache import StageSpec, cached_stage, clean, stage_key
from adaptlps.preprocess.config import MapConfig
from adaptlps.shared.store import TMP_MARK, write_array


def spec(tmp_path, version=1, voxel=0.1, data="abc"):
    return StageSpec(
        tmp_path / "ds" / "00" / "map.zarr",
        "map",
        version,
        {"map": MapConfig(voxel_m=voxel)},
        {"data": data},
    )


def writer(calls, value=1.0):
    def compute(group: zarr.Group):
        calls.append(1)
        write_array(group, "x", np.full(4, value), ("i",))
        return {"n": 4}

    return compute


def test_rerun_reuses_and_attrs(tmp_path):
    calls = []
    s = spec(tmp_path)
    out = cached_stage(s, writer(calls))
    assert out.computed and calls == [1]
    attrs = out.attrs
    assert attrs["stage"] == "map" and attrs["version"] == 1 and attrs["complete"] is True
    assert attrs["key"] == s.key and attrs["inputs"] == {"data": "abc"}
    assert attrs["parameters"]["map"]["voxel_m"] == 0.1 and attrs["stats"] == {"n": 4}
    again = cached_stage(spec(tmp_path), writer(calls))
    assert not again.computed and calls == [1]
    assert np.all(again.group["x"][:] == 1.0)


@pytest.mark.parametrize("change", [{"version": 2}, {"voxel": 0.2}, {"data": "xyz"}])
def test_changed_version_parameters_or_inputs_recompute(tmp_path, change):
    calls = []
    cached_stage(spec(tmp_path), writer(calls))
    out = cached_stage(spec(tmp_path, **change), writer(calls, 2.0))
    assert out.computed and len(calls) == 2
    assert np.all(out.group["x"][:] == 2.0)


def test_leftover_temporary_is_redone_and_removed(tmp_path):
    s = spec(tmp_path)
    # A killed run leaves a temporary (never a complete group at the final path).
    tmp = s.path.with_name(s.path.name + TMP_MARK + "123-dead")
    zarr.open_group(str(tmp), mode="w").attrs["key"] = s.key
    calls = []
    out = cached_stage(s, writer(calls))
    assert out.computed and calls == [1]
    assert not tmp.exists()


def test_incomplete_group_is_recomputed(tmp_path):
    s = spec(tmp_path)
    g = zarr.open_group(str(s.path), mode="w")
    g.attrs["key"] = s.key  # right key, but never completed
    calls = []
    assert cached_stage(s, writer(calls)).computed


def test_failure_leaves_previous_output(tmp_path):
    calls = []
    s = spec(tmp_path)
    cached_stage(s, writer(calls))

    def boom(group):
        write_array(group, "x", np.zeros(4), ("i",))
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        cached_stage(spec(tmp_path, voxel=0.3), boom)
    # The old complete output is intact, no temporary is left.
    assert np.all(zarr.open_group(str(s.path), mode="r")["x"][:] == 1.0)
    assert not list(s.path.parent.glob(f"*{TMP_MARK}*"))


def test_key_is_order_independent_and_sensitive():
    a = stage_key("s", 1, {"a": 1, "b": 2}, {"x": "1"})
    assert a == stage_key("s", 1, {"b": 2, "a": 1}, {"x": "1"})
    assert a != stage_key("s", 1, {"a": 1, "b": 3}, {"x": "1"})


def test_clean(tmp_path):
    cached_stage(spec(tmp_path), writer([]))
    (tmp_path / "ds" / "00" / f"pose.zarr{TMP_MARK}9").mkdir()
    removed = clean(tmp_path, temporaries_only=True)
    assert len(removed) == 1 and (tmp_path / "ds" / "00" / "map.zarr").exists()
    clean(tmp_path, ["ds"])
    assert not (tmp_path / "ds").exists()
