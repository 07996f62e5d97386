"""Job: what a stage task is given; the sequence readers a process keeps."""

import shutil

import numpy as np
from pipeline_world import config_text

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.runner import Pipeline


def test_a_process_keeps_its_readers_until_the_files_change(tmp_path, world_roots):
    src = tmp_path / "src"
    shutil.copytree(world_roots["src"], src)
    (tmp_path / "pipelines.toml").write_text(config_text(src, world_roots["tgt"], tmp_path))

    def job():
        cfg = load_config(tmp_path / "pipelines.toml")
        pair = cfg.pair()
        return Pipeline(cfg, progress=False).jobs(cfg.dataset("a"), pair.stages)["train"][0]

    first = job()
    reader = first.reader()
    # Every task of a stage opens its sequence: the same reader, not a new parse.
    assert job().reader() is reader
    assert first.reader(labels=False) is not reader  # other options: another reader
    # A changed pose file changes the fingerprint: a new reader that reads the new poses.
    poses = src / "sequences" / "00" / "poses.txt"
    rows = np.loadtxt(poses)
    rows[:, 3] += 1.0
    np.savetxt(poses, rows, fmt="%.9f")
    changed = job()
    assert changed.fingerprint != first.fingerprint
    fresh = changed.reader()
    assert fresh is not reader
    shift = fresh[0].T_world_sensor[:3, 3] - reader[0].T_world_sensor[:3, 3]
    assert np.allclose(np.abs(shift).sum(), 1.0)
