"""Fixtures of the trainer's tests: the toy shard stores of adaptlps.train.toy."""

from __future__ import annotations

from pathlib import Path

import pytest

from adaptlps.train.toy import write_pair, write_store


@pytest.fixture(name="write_store")
def write_store_fixture():
    """The store writer: write_store(path, role, split, n, seed, H=32, W=256, ...)."""
    return write_store


@pytest.fixture(scope="session")
def shards_dir(tmp_path_factory) -> Path:
    """A read-only synthetic shards folder shared by the session (copy before changing it)."""
    return write_pair(tmp_path_factory.mktemp("shards") / "shards", source=True)


@pytest.fixture
def tiny_cfg(tmp_path):
    """A fast config: a small model, 2 steps per epoch, no workers, no progress bar."""
    from adaptlps.train.config import ModelConfig, TrainConfig

    def make(**changes):
        base = dict(
            model=ModelConfig(width=8, decoder_width=16),
            batch_size=2,
            crop_width=128,
            epochs=2,
            workers=0,
            progress=False,
            out_dir=str(tmp_path / "run"),
            eval_batch_size=4,
            optimizer="adam",
            lr=1e-3,
        )
        base.update(changes)
        return TrainConfig(**base)

    return make
