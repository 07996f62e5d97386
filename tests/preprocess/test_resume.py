"""A run killed at any moment (kill -9) and rerun ends with outputs identical to an
uninterrupted run's."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from pipeline_world import config_text

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.executor import make_executor
from adaptlps.preprocess.runner import Pipeline
from adaptlps.shared.store import TMP_MARK


def arrays_and_attrs(root: Path) -> dict:
    """Every array and attribute of every zarr store under root (provenance left out)."""
    out = {}
    for store in sorted(root.rglob("*.zarr")):
        if (
            TMP_MARK in str(store)
            or ".parts" in str(store)
            or any(p.suffix == ".zarr" for p in store.parents)
        ):
            continue
        rel = str(store.relative_to(root))

        def walk(g, prefix, rel=rel):
            attrs = {k: v for k, v in g.attrs.items() if k != "provenance"}
            out[f"{rel}/{prefix}@attrs"] = attrs
            for name, arr in g.arrays():
                out[f"{rel}/{prefix}{name}"] = arr[...]
            for name, child in g.groups():
                walk(child, f"{prefix}{name}/", rel)

        walk(zarr.open_group(str(store), mode="r"), "")
    return out


def assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        if k.endswith("@attrs"):
            assert a[k] == b[k], k
        else:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


def wait_for(pattern: Path, proc: subprocess.Popen, timeout: float = 120.0) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if list(pattern.parent.glob(pattern.name)) if pattern.parent.exists() else []:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def world_config(folder: Path, world_roots, **kw) -> Path:
    """A pipelines.toml of the test world whose cache and shards lie in ``folder``."""
    folder.mkdir()
    path = folder / "pipelines.toml"
    path.write_text(config_text(world_roots["src"], world_roots["tgt"], folder, **kw))
    return path


def reference_run(folder: Path, world_roots) -> None:
    """An uninterrupted run in this process: what the other runs must reproduce."""
    cfg = load_config(world_config(folder, world_roots))
    Pipeline(cfg, progress=False).virtual_scans(cfg.pair())


def test_interrupted_stage_resumes_to_identical_outputs(tmp_path, world_roots, monkeypatch):
    """In-process: a stage dies after some of its parts; the rerun reuses them and matches."""
    from adaptlps.preprocess.stages import raycast

    ref = tmp_path / "ref"
    reference_run(ref, world_roots)

    run = tmp_path / "run"
    cfg = load_config(world_config(run, world_roots))
    real = raycast._compute_part
    calls = []

    def dying(job, start, stop):
        compute = real(job, start, stop)

        def wrapped(group):
            calls.append(start)
            if len(calls) == 2:
                raise KeyboardInterrupt  # killed while writing the second part
            return compute(group)

        return wrapped

    monkeypatch.setattr(raycast, "_compute_part", dying)
    with pytest.raises(KeyboardInterrupt):
        Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    parts = sorted(p.name for p in (run / "cache/a/00/raycast@b.parts").glob("*.zarr"))
    assert parts == ["000000-000005.zarr"] and not list(run.rglob(f"*{TMP_MARK}*"))
    monkeypatch.setattr(raycast, "_compute_part", real)
    report = Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    assert report.computed["raycast@b"] == 2  # the finished part was reused
    assert_same(arrays_and_attrs(ref / "cache"), arrays_and_attrs(run / "cache"))
    assert_same(arrays_and_attrs(ref / "shards"), arrays_and_attrs(run / "shards"))


@pytest.mark.slow
def test_killed_runs_resume_to_identical_outputs(tmp_path, world_roots):
    # Reference: an uninterrupted run in this process.
    ref = tmp_path / "ref"
    reference_run(ref, world_roots)

    run = tmp_path / "run"
    world_config(run, world_roots, workers=2)
    cmd = [
        sys.executable,
        "-m",
        "adaptlps.preprocess.cli",
        "virtual-scans",
        "--config",
        str(run / "pipelines.toml"),
        "--no-progress",
    ]
    seq = run / "cache" / "a" / "00"
    # Kill it twice, mid-stage (a part done, the stage not), with SIGKILL to the group.
    for marker in ("mesh.parts/*.zarr", "raycast@b.parts/*.zarr"):
        proc = subprocess.Popen(
            cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        reached = wait_for(seq / marker, proc)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert reached, proc.stderr.read().decode()[-2000:]
    # Rerun to completion.
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert not list(run.rglob(f"*{TMP_MARK}*")) and not list(run.rglob("*.parts"))
    assert_same(arrays_and_attrs(ref / "cache"), arrays_and_attrs(run / "cache"))
    assert_same(arrays_and_attrs(ref / "shards"), arrays_and_attrs(run / "shards"))


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_outputs(tmp_path, world_roots):
    distributed = pytest.importorskip("distributed")
    ref = tmp_path / "ref"
    reference_run(ref, world_roots)
    out = tmp_path / "dask"
    cfg = load_config(world_config(out, world_roots))
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        with make_executor(scheduler=cluster.scheduler_address) as ex:
            Pipeline(cfg, ex, progress=False).virtual_scans(cfg.pair())
    assert_same(arrays_and_attrs(ref / "shards"), arrays_and_attrs(out / "shards"))
