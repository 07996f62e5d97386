"""The stage cache: the only code that decides whether a stage's output is recomputed.

Each stage's output is a zarr group, ``cache/<dataset>/<sequence>/<stage>.zarr``, built through
``adaptlps.shared.store.atomic_store`` (a temporary folder renamed into place when whole). Its
attributes hold::

    stage, version, parameters (the stage's config as JSON), inputs (name -> key of each input:
    upstream stage keys, dataset fingerprints), key, the stage's own statistics, provenance,
    complete (written last).

``key`` hashes the stage name, its ``VERSION``, the parameters and the input keys. A complete
group whose key matches is reused; anything else (missing, incomplete, another key, a leftover
temporary of a killed run) is recomputed from scratch. Because keys chain (a stage's inputs are
its upstream stages' keys), changing a parameter recomputes exactly the stages downstream of it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import zarr

from adaptlps.shared.jsonio import to_jsonable
from adaptlps.shared.store import TMP_MARK, atomic_store, open_store, read_attrs

KEY_ATTR = "key"


def canonical(value) -> str:
    """Canonical JSON of a value (sorted keys, no whitespace; dataclasses as dicts), for hashing."""
    return json.dumps(to_jsonable(value), sort_keys=True, separators=(",", ":"))


def stage_key(stage: str, version: int, parameters, inputs: Mapping[str, str]) -> str:
    """The cache key of a stage run: sha256 of its name, version, parameters and input keys."""
    text = canonical(
        {"stage": stage, "version": version, "parameters": parameters, "inputs": inputs}
    )
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class StageSpec:
    """What identifies one stage output.

    Attributes:
        path: the group's folder.
        stage: stage name (e.g. "pose", "raycast@nuscenes").
        version: the stage's VERSION (bump it when outputs change).
        parameters: the stage's parameters (a dataclass or JSON-able dict).
        inputs: input name -> key (upstream stage keys, dataset fingerprints).
    """

    path: Path
    stage: str
    version: int
    parameters: object
    inputs: Mapping[str, str]

    @property
    def key(self) -> str:
        """The cache key."""
        return stage_key(self.stage, self.version, self.parameters, self.inputs)

    def is_current(self) -> bool:
        """True when the complete group at ``path`` holds this key (the stage can be skipped)."""
        return cached_key(self.path) == self.key


def cached_key(path: str | os.PathLike) -> str | None:
    """The key of the complete group at ``path``, or None (missing or incomplete)."""
    attrs = read_attrs(path)
    if not attrs or not attrs.get("complete", False):
        return None
    return attrs.get(KEY_ATTR)


@dataclass(frozen=True)
class StageOutput:
    """A finished stage output: its group (read-only), key and whether this call computed it."""

    group: zarr.Group
    key: str
    computed: bool

    @property
    def attrs(self) -> dict:
        """The group's attributes."""
        return dict(self.group.attrs)


def cached_stage(
    spec: StageSpec,
    compute: Callable[[zarr.Group], Mapping | None],
    extra_attrs: Mapping | None = None,
    force: bool = False,
) -> StageOutput:
    """Reuse the stage output when its key matches, else compute it atomically.

    Args:
        spec: where the output lives and what identifies it.
        compute: writes the stage's arrays into the (temporary) group it is given; may return
            statistics to store as attributes (JSON-able).
        extra_attrs: more attributes (e.g. the shard schema's).
        force: recompute even when the key matches.

    Returns:
        The output. On an exception inside ``compute`` nothing is left at ``spec.path`` but
        what was there before (an older complete output stays usable).
    """
    key = spec.key
    if not force and cached_key(spec.path) == key:
        return StageOutput(open_store(spec.path), key, computed=False)
    attrs = {
        **(extra_attrs or {}),
        "stage": spec.stage,
        "version": spec.version,
        "parameters": json.loads(canonical(spec.parameters)),
        "inputs": dict(spec.inputs),
        KEY_ATTR: key,
    }
    with atomic_store(spec.path, attrs) as group:
        stats = compute(group)
        if stats:
            group.attrs.update(to_jsonable({"stats": dict(stats)}))
    return StageOutput(open_store(spec.path), key, computed=True)


def remove_parts(folder: Path) -> None:
    """Delete a folder of part stores once they are merged into the stage's group."""
    shutil.rmtree(folder, ignore_errors=True)


def clean(
    cache_dir: Path, datasets: Iterable[str] | None = None, temporaries_only: bool = False
) -> list[Path]:
    """Delete cached stage outputs.

    Args:
        cache_dir: the cache root.
        datasets: only these datasets' folders (None: all).
        temporaries_only: only leftovers of killed runs (``*.tmp-*``) and part stores.

    Returns:
        The paths deleted.
    """
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        return []
    roots = [cache_dir / d for d in datasets] if datasets is not None else [cache_dir]
    removed = []
    for root in roots:
        if not root.exists():
            continue
        if not temporaries_only:
            shutil.rmtree(root)
            removed.append(root)
            continue
        for path in sorted(root.rglob(f"*{TMP_MARK}*")) + sorted(root.rglob("*.parts")):
            if path.exists():
                shutil.rmtree(path, ignore_errors=True)
                removed.append(path)
    return removed
