"""Preview PNGs: range images of source, virtual and target scans, and a bird's-eye map tile.

For a chosen frame: the source scan (with its own sensor), the virtual scan (the source rendered
as the target sensor), a real target scan, and, for synthetic worlds, the true target-sensor
scan at the same pose; each as three range images coloured by range, intensity and semantic
class. A second figure shows one tile of the static map from above, coloured by class, with the
sensor trajectory. Rendering uses matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adaptlps.shared.labels import CHALLENGE16

# A fixed colour per class of the common label space (ignore = black).
CLASS_COLOURS = np.array(
    [
        [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245],
        [0, 255, 255], [200, 180, 0], [255, 0, 0], [255, 240, 150], [135, 60, 0],
        [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75], [150, 240, 80],
        [230, 230, 250], [0, 175, 0],
    ],
    np.uint8,
)  # fmt: skip


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def colour_range(range_m: np.ndarray, max_m: float = 80.0) -> np.ndarray:
    """(H, W, 3) uint8: range through a perceptual colour map, black where empty."""
    plt = _plt()
    rgb = (plt.get_cmap("turbo")(np.clip(range_m / max_m, 0, 1))[..., :3] * 255).astype(np.uint8)
    rgb[range_m <= 0] = 0
    return rgb


def colour_intensity(intensity: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: intensity in grey, black where empty."""
    g = (np.clip(intensity, 0, 1) * 255).astype(np.uint8)
    rgb = np.repeat(g[..., None], 3, axis=-1)
    rgb[~mask] = 0
    return rgb


def colour_semantic(semantic: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: a colour per class."""
    return CLASS_COLOURS[np.clip(semantic, 0, len(CLASS_COLOURS) - 1)]


def range_image_figure(
    panels: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], path: Path, max_m: float = 80.0
) -> Path:
    """Write a PNG: one row per panel (title, range, intensity, semantic), three columns.

    Args:
        panels: (title, range (H, W), intensity (H, W), semantic (H, W)) per scan; images may
            differ in size.
        path: the PNG to write.
        max_m: range of the colour map's top.
    """
    plt = _plt()
    fig, axes = plt.subplots(
        len(panels),
        3,
        figsize=(18, 1.1 * len(panels) + 0.9 * sum(p[1].shape[0] / 64 for p in panels)),
        squeeze=False,
    )
    for row, (title, rng, inten, sem) in enumerate(panels):
        mask = rng > 0
        # Rows are beams: stretch them so that 32- and 64-beam images read alike.
        for col, (name, img) in enumerate(
            (
                ("range", colour_range(rng, max_m)),
                ("intensity", colour_intensity(inten, mask)),
                ("semantic", colour_semantic(sem)),
            )
        ):
            ax = axes[row, col]
            ax.imshow(
                img, aspect=4.0 * 64 / max(img.shape[0], 1) / 4.0 * 4, interpolation="nearest"
            )
            ax.set_title(f"{title}: {name}", fontsize=8)
            ax.set_axis_off()
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=CLASS_COLOURS[i] / 255.0)
        for i in range(1, CHALLENGE16.num_classes)
    ]
    fig.legend(
        handles, CHALLENGE16.names[1:], loc="lower center", ncol=8, fontsize=7, frameon=False
    )
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def map_tile_figure(
    points: np.ndarray, semantic: np.ndarray, trajectory: np.ndarray, path: Path, title: str = ""
) -> Path:
    """Write a PNG: a map tile from above, coloured by class, with the sensor trajectory.

    Args:
        points: (M, 3) map-frame voxel positions of the tile (and around it).
        semantic: (M,) classes.
        trajectory: (S, 3) sensor positions in the map frame.
        path: the PNG to write.
        title: figure title.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 9))
    order = np.argsort(points[:, 2], kind="stable")  # draw high points last (walls over road)
    ax.scatter(
        points[order, 0],
        points[order, 1],
        c=CLASS_COLOURS[semantic[order]] / 255.0,
        s=2.0,
        marker=".",
        linewidths=0,
    )
    lo, hi = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    inside = np.all((trajectory[:, :2] >= lo - 5) & (trajectory[:, :2] <= hi + 5), axis=1)
    ax.plot(trajectory[:, 0], trajectory[:, 1], "-", color="black", lw=0.8, alpha=0.4)
    ax.plot(trajectory[inside, 0], trajectory[inside, 1], ".", color="black", ms=2)
    ax.set_xlim(lo[0] - 5, hi[0] + 5)
    ax.set_ylim(lo[1] - 5, hi[1] + 5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def preview_pair(
    pipeline, pair, frames: list[int], out_dir: Path, sequence: str | None = None
) -> list[Path]:
    """PNGs of chosen frames of a pair's first (or given) source sequence, and a map tile.

    Runs whatever stages are missing first (through the pipeline's cache).

    Returns:
        The written paths.
    """
    from adaptlps.preprocess import fidelity
    from adaptlps.preprocess.runner import virtual_sensor
    from adaptlps.preprocess.stages.aggregate import StaticMap, map_spec
    from adaptlps.preprocess.stages.intensity import intensity_of, intensity_spec
    from adaptlps.preprocess.stages.raycast import raycast_spec, virtual_scan_of
    from adaptlps.preprocess.stages.scans import open_sequence, read_scan
    from adaptlps.shared.errors import DataError
    from adaptlps.shared.range_image import project_points
    from adaptlps.shared.store import open_store

    cfg = pipeline.config
    src, tgt = cfg.dataset(pair.source), cfg.dataset(pair.target)
    pipeline.virtual_scans(pair)
    target = virtual_sensor(pipeline, pair)
    jobs = [j for js in pipeline.jobs(src, pair.stages).values() for j in js]
    job = next((j for j in jobs if j.sequence == sequence), None) if sequence else jobs[0]
    if job is None:
        raise DataError(f"dataset {src.name!r}", f"no sequence {sequence!r}")
    job = job.with_virtual_sensor(target)
    tgt_jobs = [j for js in pipeline.jobs(tgt, pair.stages).values() for j in js]
    rays, inten = open_store(raycast_spec(job).path), open_store(intensity_spec(job).path)
    reader = open_sequence(src, job.sequence)
    tgt_reader = open_sequence(tgt, tgt_jobs[0].sequence, labels=True)
    try:
        gt = fidelity.ground_truth_store(src.root, src.ground_truth)
    except DataError:
        gt = None
    out_dir = Path(out_dir)
    written = []
    max_m = max(src.sensor.max_range_m, tgt.sensor.max_range_m) * 0.6
    for f in frames:
        if not 0 <= f < job.n_scans:
            raise DataError(job.where(), f"no frame {f} (the sequence has {job.n_scans} scans)")
        scan = read_scan(reader, f, src.name, job.sequence)
        ri = project_points(
            src.sensor, scan.points, scan.intensity, scan.semantic, scan.instance, scan.ring
        )
        vs, _ = virtual_scan_of(rays, f)
        panels = [
            (f"source {src.name} ({src.sensor.name})", ri.image[0], ri.image[4], ri.semantic),
            (
                f"virtual {src.name}->{tgt.name} ({target.sensor.name})",
                vs.range_m,
                intensity_of(inten, f),
                vs.semantic,
            ),
        ]
        t_scan = read_scan(
            tgt_reader, min(f, len(tgt_reader) - 1), tgt.name, tgt_jobs[0].sequence, labels=False
        )
        tri = project_points(
            tgt.sensor,
            t_scan.points,
            t_scan.intensity,
            t_scan.semantic,
            t_scan.instance,
            t_scan.ring,
        )
        t_sem = tri.semantic if tri.semantic is not None else np.zeros(tgt.sensor.shape, np.uint8)
        panels.append(
            (f"real target {tgt.name} frame {t_scan.frame}", tri.image[0], tri.image[4], t_sem)
        )
        if gt is not None and tgt.sensor.name in gt:
            truth = fidelity.gt_image(
                gt, tgt.sensor.name, fidelity.gt_index(gt, job.sequence, scan.frame)
            )
            panels.append(
                (
                    f"ground truth {tgt.sensor.name} (ideal)",
                    truth.range_m,
                    truth.intensity,
                    truth.semantic,
                )
            )
        written.append(
            range_image_figure(
                panels, out_dir / f"{src.name}-to-{tgt.name}_{job.sequence}_{f:06d}.png", max_m
            )
        )
    # The bird's-eye view: the tile under the first chosen frame.
    static_map = StaticMap(open_store(map_spec(job).path))
    positions = static_map.group["positions"][:]
    if len(static_map.tile_ij):
        p = positions[frames[0] if frames else 0]
        lo, hi = static_map.bounds()
        centre = 0.5 * (lo + hi)
        k = int(np.argmin(np.linalg.norm(centre[:, :2] - p[:2], axis=1)))
        tile = static_map.tile(k)
        written.append(
            map_tile_figure(
                tile.points,
                tile.semantic,
                positions,
                out_dir / f"{src.name}_{job.sequence}_map_tile_{tile.ij[0]}_{tile.ij[1]}.png",
                f"{src.name}/{job.sequence} static map tile {tile.ij} ({len(tile)} voxels) "
                "and the trajectory",
            )
        )
    return written
