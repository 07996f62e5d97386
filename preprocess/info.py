"""``adaptlps-preprocess info``: what a dataset holds, per sequence, and its estimated sensor.

For each sequence: the number of scans, points per scan, points per class in the label space,
the number of instances, the mounting height and tilt from the RANSAC road plane (median over
the scans read), and the number of beams (nuScenes: distinct rings; SemanticKITTI: rings found by
scan unfolding; PandaSet: the released pickles have no ring or point order to count beams by, so
only the number of occupied rows of the Pandar64 table under nearest-beam projection is shown).
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import asdict, dataclass, field

import click
import numpy as np

from adaptlps.preprocess.datasets import READERS, Reader, list_sequences, open_reader
from adaptlps.shared.errors import AdaptLPSError
from adaptlps.shared.estimation import (
    beam_elevations_from_order,
    beam_elevations_from_rings,
    count_beams,
    fit_road_plane,
)
from adaptlps.shared.jsonio import json_option, to_stdout, write_json
from adaptlps.shared.labels import LABEL_SPACES, label_space
from adaptlps.shared.sensors import preset

_NOTES = {
    "pandaset": "PandaSet heights are relative to the lidar pose origin, which is not the optical "
    "centre (SPEC-datasets.md 1.2); beams cannot be detected from the released pickles",
}


@dataclass
class SequenceInfo:
    """Statistics of one sequence (over the scans read)."""

    sequence: str
    scans: int
    scans_read: int
    has_poses: bool
    points_per_scan: list[int] = field(default_factory=list)
    labelled: bool = False
    points_per_class: dict[str, int] = field(default_factory=dict)
    instances: int | None = None
    height_m: float | None = None
    tilt_deg: float | None = None
    planes_found: int = 0
    beams: int | None = None
    beams_method: str = ""
    occupied_rows: int | None = None
    elevation_first_deg: float | None = None
    elevation_last_deg: float | None = None
    elevations_monotonic: bool | None = None


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def sequence_info(
    reader: Reader, space: str = "challenge16", max_scans: int | None = None
) -> SequenceInfo:
    """Read (up to ``max_scans`` evenly spaced) scans of a sequence and summarise them.

    Args:
        reader: the open sequence.
        space: the label space the reader was opened with.
        max_scans: read at most this many scans (None: all).
    """
    n = len(reader)
    count = n if not max_scans or max_scans >= n else max_scans
    picks = np.unique(np.round(np.linspace(0, n - 1, count)).astype(int)) if n else []
    info = SequenceInfo(reader.sequence, n, len(picks), reader.has_poses)
    space = label_space(space)
    class_counts = np.zeros(space.num_classes, np.int64)
    labelled = False
    instance_ids: set[int] = set()
    heights, tilts, beams, rows = [], [], [], []
    elevations = None
    for i in picks:
        scan = reader[int(i)]
        info.points_per_scan.append(len(scan))
        if scan.semantic is not None:
            labelled = True
            class_counts += np.bincount(scan.semantic, minlength=space.num_classes)
        if scan.instance is not None:
            instance_ids.update(np.unique(scan.instance[scan.instance > 0]).tolist())
            info.instances = len(instance_ids)
        plane = fit_road_plane(scan.points)
        if plane.ok:
            heights.append(plane.height_m)
            tilts.append(plane.tilt_deg)
        if scan.ring is not None:
            beams.append(count_beams(scan.points, scan.ring))
            # SemanticKITTI has no ring field: its reader's rings come from scan unfolding.
            unfolded = type(reader).__name__ == "SemanticKittiReader"
            info.beams_method = "scan unfolding" if unfolded else "distinct ring indices"
            el = beam_elevations_from_rings(scan.points, scan.ring)
        elif reader.sensor == "pandar64":
            r, _, _ = preset("pandar64").project(scan.points)
            rows.append(int(np.unique(r).size))
            el = None
        else:
            beams.append(count_beams(scan.points))
            info.beams_method = "scan unfolding"
            el = beam_elevations_from_order(scan.points)
        if el is not None and (elevations is None or len(el) > len(elevations)):
            elevations = el
    info.labelled = labelled
    if labelled:
        info.points_per_class = {space.names[k]: int(c) for k, c in enumerate(class_counts) if c}
    info.height_m, info.tilt_deg, info.planes_found = _median(heights), _median(tilts), len(heights)
    info.beams = max(beams) if beams else None
    info.occupied_rows = max(rows) if rows else None
    if elevations is not None and np.isfinite(elevations).any():
        el = elevations[np.isfinite(elevations)]
        info.elevation_first_deg, info.elevation_last_deg = float(el[0]), float(el[-1])
        info.elevations_monotonic = bool(np.all(np.diff(el) > 0) or np.all(np.diff(el) < 0))
    return info


def _points_text(points: list[int]) -> str:
    if not points:
        return "-"
    lo, hi = min(points), max(points)
    if lo == hi:
        return f"{lo:,}"
    return f"{int(np.mean(points)):,} ({lo:,}-{hi:,})"


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def render_table(fmt: str, root: str, space: str, infos: list[SequenceInfo]) -> str:
    """The human-readable report."""
    lines = [f"{fmt} at {root} (label space {space})", ""]
    header = ["sequence", "scans", "read", "points/scan", "instances", "height_m", "tilt_deg"]
    header.append("beams")
    rows = []
    for s in infos:
        beams = f"{s.beams} ({s.beams_method})" if s.beams is not None else "n/a"
        if s.occupied_rows is not None:
            beams = f"n/a ({s.occupied_rows} of 64 pandar64 rows occupied)"
        rows.append(
            [
                s.sequence,
                f"{s.scans:,}",
                f"{s.scans_read:,}",
                _points_text(s.points_per_scan),
                _fmt(s.instances, ","),
                _fmt(s.height_m, ".2f"),
                _fmt(s.tilt_deg, ".2f"),
                beams,
            ]
        )
    lines += _columns(header, rows)
    labelled = [s for s in infos if s.labelled]
    if labelled:
        lines += ["", "points per class (scans read):"]
        names = [
            n for n in label_space(space).names if any(n in s.points_per_class for s in labelled)
        ]
        class_rows = [[n] + [f"{s.points_per_class.get(n, 0):,}" for s in labelled] for n in names]
        lines += _columns(["class"] + [s.sequence for s in labelled], class_rows)
    notes = []
    for s in infos:
        if not s.has_poses:
            notes.append(f"{s.sequence}: read with identity poses (no pose files)")
        if s.elevation_first_deg is not None:
            rising = s.elevation_last_deg > s.elevation_first_deg
            trend = "rising" if rising else "falling"
            if not s.elevations_monotonic:
                trend = "NOT monotonic"
            order = "unfolded ring (0 = top)"
            if "ring" in s.beams_method:
                order = "ring index (0 = lowest)"
            notes.append(
                f"{s.sequence}: median elevation per {order}: {s.elevation_first_deg:+.2f} .. "
                f"{s.elevation_last_deg:+.2f} deg, {trend}"
            )
        if s.planes_found < s.scans_read:
            notes.append(
                f"{s.sequence}: road plane found in {s.planes_found} of {s.scans_read} scans"
            )
    if fmt in _NOTES:
        notes.append(_NOTES[fmt])
    if notes:
        lines += ["", "notes:"] + [f"  {n}" for n in notes]
    return "\n".join(lines)


def _columns(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    out = []
    for r in [header, *rows]:
        cells = [r[0].ljust(widths[0])]
        cells += [c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)]
        out.append("  ".join(cells).rstrip())
    return out


@click.command("info")
@click.option("--format", "fmt", type=click.Choice(sorted(READERS)), required=True)
@click.argument("root", type=click.Path(file_okay=False, path_type=str))
@json_option("Write the summary as JSON to PATH ('-' or no PATH: stdout, instead of the table).")
@click.option("--sequence", "sequences", multiple=True, help="Only this sequence (repeatable).")
@click.option("--split", default="all", show_default=True, help="Split whose sequences to show.")
@click.option("--max-scans", type=click.IntRange(min=1), default=None, help="Read at most N scans.")
@click.option(
    "--label-space",
    type=click.Choice(sorted(LABEL_SPACES)),
    default="challenge16",
    show_default=True,
)
def info(fmt, root, json_path, sequences, split, max_scans, label_space):
    """Summarise a dataset: scans, points, classes, instances, mounting height, tilt, beams."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            names = list(sequences) or list_sequences(fmt, root, split)
            readers = [open_reader(fmt, root, s, label_space=label_space) for s in names]
            infos = [sequence_info(r, label_space, max_scans) for r in readers]
        except AdaptLPSError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(1)
    for message in dict.fromkeys(str(w.message) for w in caught):
        click.echo(f"warning: {message}", err=True)
    if json_path:
        doc = {
            "format": fmt,
            "root": str(root),
            "label_space": label_space,
            "note": _NOTES.get(fmt),
            "sequences": [asdict(s) for s in infos],
        }
        try:
            write_json(json_path, doc)
        except AdaptLPSError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(1)
    if not to_stdout(json_path):  # stdout carries the JSON alone
        click.echo(render_table(fmt, str(root), label_space, infos))
