"""How faithful virtual scans are: compared with the true target-sensor scans of a synthetic world.

The synthetic world's ground-truth store (``groundtruth.zarr`` beside the generated dataset,
see ``adaptlps.preprocess.synth.groundtruth``) holds, for every source frame, the *ideal* scan
of each other sensor preset at the same ego pose. Each virtual scan is compared pixel by pixel
with it:

- hit-mask IoU: pixels with a return in both / in either;
- absolute range error on pixels hit in both: median and 90th percentile;
- semantic agreement: share of pixels hit and labelled in both whose class matches (ignore,
  0, on either side is no label: a source dataset without a class maps it to ignore);
- instance agreement: share of pixels hit in both, on a thing in either, whose instance matches
  once each predicted instance is mapped to the true one it overlaps most (ids need not match);
- Wasserstein-1 distance between the intensity distributions of all returns.

Semantic and instance agreement count only the classes the source dataset can express (a
SemanticKITTI source has no barrier, trailer, traffic cone or construction vehicle: its labels
send them to other classes or ignore, whatever the geometry).

The same metrics for the naive baseline a user would try first: the single source scan's points
moved into the target sensor's frame and projected into its image (nearest point per pixel).
Both are also compared on their common support (pixels both return): naive re-projection only
returns where source points happen to fall, which are the easier pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import wasserstein_distance

from adaptlps.preprocess import kernels
from adaptlps.shared.errors import DataError
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.shared.sensors import SensorModel
from adaptlps.shared.store import open_store

GT_STORE = "groundtruth.zarr"


@dataclass
class Image:
    """A range image with labels (one scan), the unit the metrics compare.

    Attributes:
        range_m: (H, W) float32, 0 where no return.
        semantic: (H, W) uint8.
        instance: (H, W) uint32.
        intensity: (H, W) float32.
    """

    range_m: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    intensity: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, a return."""
        return self.range_m > 0


@dataclass
class FidelityAccumulator:
    """Sums over scans of what the metrics need (pooled over every pixel of every scan).

    Attributes:
        classes: (num_classes,) bool, the classes semantic and instance agreement count (the
            ones the source dataset's labels can express); None: all.
    """

    inter: int = 0
    union: int = 0
    errors: list = field(default_factory=list)
    sem_match: int = 0
    sem_total: int = 0
    inst_pairs: dict = field(default_factory=dict)
    inst_total: int = 0
    pred_intensity: list = field(default_factory=list)
    true_intensity: list = field(default_factory=list)
    n_scans: int = 0
    classes: np.ndarray | None = None
    row_inter: np.ndarray | None = None
    row_union: np.ndarray | None = None

    def add(self, pred: Image, truth: Image) -> None:
        """Add one scan pair."""
        pm, tm = pred.mask, truth.mask
        both = pm & tm
        self.inter += int(both.sum())
        self.union += int((pm | tm).sum())
        if self.row_inter is None:
            self.row_inter = np.zeros(pm.shape[0], np.int64)
            self.row_union = np.zeros(pm.shape[0], np.int64)
        self.row_inter += both.sum(axis=1)
        self.row_union += (pm | tm).sum(axis=1)
        self.errors.append(np.abs(pred.range_m[both] - truth.range_m[both]).astype(np.float32))
        # Pixels labelled on both sides: ignore (0) is "no label", not a wrong one (a source
        # dataset without a class, e.g. SemanticKITTI's trailers, maps it to ignore).
        labelled = both & (truth.semantic > 0) & (pred.semantic > 0)
        if self.classes is not None:
            # Only classes the source dataset can express: a SemanticKITTI source has no
            # barrier or trailer, so its labels cannot agree there, whatever the geometry.
            expressible = self.classes[truth.semantic]
            labelled &= expressible
            both = both & expressible
        self.sem_match += int((pred.semantic[labelled] == truth.semantic[labelled]).sum())
        self.sem_total += int(labelled.sum())
        things = both & ((pred.instance > 0) | (truth.instance > 0))
        # Instance pairs per scan (ids are only unique within a scan's sequence): count every
        # (pred, true) pair; agreement maps each pred id to its most overlapping true id.
        p = pred.instance[things].astype(np.int64)
        t = truth.instance[things].astype(np.int64)
        scan_key = self.n_scans
        pairs, counts = (
            np.unique(np.stack([p, t], axis=1), axis=0, return_counts=True)
            if len(p)
            else (np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
        )
        for (a, b), c in zip(pairs.tolist(), counts.tolist(), strict=True):
            self.inst_pairs[(scan_key, a, b)] = c
        self.inst_total += int(things.sum())
        self.pred_intensity.append(pred.intensity[pm].astype(np.float32))
        self.true_intensity.append(truth.intensity[tm].astype(np.float32))
        self.n_scans += 1

    def hit_iou_of_rows(self, rows: np.ndarray) -> float:
        """Hit-mask IoU over the image rows ``rows`` only (bool (H,) or indices)."""
        if self.row_inter is None:
            return float("nan")
        union = int(self.row_union[rows].sum())
        return int(self.row_inter[rows].sum()) / union if union else float("nan")

    def metrics(self) -> dict:
        """The metrics (see the module docstring)."""
        err = np.concatenate(self.errors) if self.errors else np.zeros(0, np.float32)
        best: dict = {}
        for (s, a, b), c in self.inst_pairs.items():
            if a == 0:
                continue  # unmatched "no instance" predictions count as disagreement
            key = (s, a)
            if c > best.get(key, (0, None))[0]:
                best[key] = (c, b)
        agree = sum(
            c
            for (s, a, b), c in self.inst_pairs.items()
            if a != 0 and b != 0 and best[(s, a)][1] == b
        )
        pi = np.concatenate(self.pred_intensity) if self.pred_intensity else np.zeros(0)
        ti = np.concatenate(self.true_intensity) if self.true_intensity else np.zeros(0)
        return {
            "scans": self.n_scans,
            "hit_iou": self.inter / max(self.union, 1),
            "range_error_median_m": float(np.median(err)) if err.size else float("nan"),
            "range_error_p90_m": float(np.percentile(err, 90)) if err.size else float("nan"),
            "semantic_agreement": self.sem_match / max(self.sem_total, 1),
            "instance_agreement": agree / max(self.inst_total, 1),
            "intensity_w1": float(wasserstein_distance(pi, ti))
            if pi.size and ti.size
            else float("nan"),
        }


def naive_projection(
    points: np.ndarray,
    intensity: np.ndarray,
    semantic: np.ndarray,
    instance: np.ndarray,
    T_target_source: np.ndarray,
    sensor: SensorModel,
) -> Image:
    """The naive baseline: a source scan's points projected into the target sensor's image.

    Args:
        points: (N, 3) float32 source points, source sensor frame.
        intensity, semantic, instance: (N,) per point.
        T_target_source: (4, 4) maps source-frame points into the target sensor's frame.
        sensor: the target sensor.
    """
    p = kernels.transform_f64(
        np.asarray(T_target_source, np.float64), np.asarray(points, np.float32)
    ).astype(np.float32)
    row, col, rng = sensor.project(p)
    H, W = sensor.shape
    ok = (rng >= sensor.min_range_m) & (rng <= sensor.max_range_m)
    # Points outside the vertical field of view do not belong to any beam.
    el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(rng, 1e-9), -1, 1)))
    step = np.abs(np.diff(sensor.elevations_deg)).max() if sensor.height > 1 else 1.0
    ok &= (el <= sensor.fov_up_deg + step / 2) & (el >= sensor.fov_down_deg - step / 2)
    rows = np.where(ok, row, -1).astype(np.int64)
    idx = kernels.nearest_per_pixel(rows, col.astype(np.int64), rng, H, W)
    m = idx >= 0
    k = idx[m]

    def scatter(values, dtype):
        out = np.zeros((H, W), dtype)
        out[m] = np.asarray(values)[k]
        return out

    return Image(
        scatter(rng, np.float32),
        scatter(semantic, np.uint8),
        scatter(instance, np.uint32),
        scatter(intensity, np.float32),
    )


def coverage_ratio(
    virtual_mask: np.ndarray,
    naive_mask: np.ndarray,
    target: SensorModel,
    source: SensorModel,
) -> dict:
    """Returns of a virtual scan against naive re-projection, in the source's vertical FOV.

    Only the target rows whose beams lie within the source sensor's elevations count (above or
    below them a virtual scan has only what other poses saw).

    Args:
        virtual_mask, naive_mask: (H, W) bool returns of the target sensor's image.
        target: the target sensor (its rows).
        source: the source sensor (its vertical field of view).

    Returns:
        {"virtual": share of the rows' pixels returned, "naive": likewise, "ratio": virtual /
        naive, "rows": rows counted, "per_row": {elevation_deg: {"virtual", "naive",
        "ratio"}}}.
    """
    el = np.asarray(target.elevations_deg)
    rows = (el >= min(source.elevations_deg)) & (el <= max(source.elevations_deg))
    v = np.asarray(virtual_mask, bool)[rows]
    n = np.asarray(naive_mask, bool)[rows]
    per_row = {}
    for e, vr, nr in zip(el[rows].tolist(), v.mean(axis=1), n.mean(axis=1), strict=True):
        per_row[round(e, 2)] = {
            "virtual": float(vr),
            "naive": float(nr),
            "ratio": float(vr / nr) if nr > 0 else float("nan"),
        }
    vm, nm = float(v.mean()) if v.size else 0.0, float(n.mean()) if n.size else 0.0
    return {
        "virtual": vm,
        "naive": nm,
        "ratio": vm / nm if nm > 0 else float("nan"),
        "rows": int(rows.sum()),
        "per_row": per_row,
    }


def render_scan_alone(
    points: np.ndarray,
    semantic: np.ndarray,
    source: SensorModel,
    target: SensorModel,
    map_cfg,
    ray_cfg,
    T_target_source: np.ndarray | None = None,
) -> dict:
    """One scan as the whole static map, rendered by the target sensor from the source pose.

    The sparsest map there is (every gap between the source's rings stays open): the test and
    benchmark of how surfels are sized.

    Args:
        points: (N, 3) float32 source points, source sensor frame.
        semantic: (N,) uint8 classes (challenge16).
        source, target: the sensors.
        map_cfg, ray_cfg: MapConfig and RaycastConfig.
        T_target_source: (4, 4) the target sensor's pose in the source frame (default: the
            same pose).

    Returns:
        {"virtual": VirtualScan, "naive": Image, "coverage": ``coverage_ratio``, "voxels": int}.
    """
    from adaptlps.preprocess.stages.aggregate import StaticPoints, aggregate_static_map
    from adaptlps.preprocess.stages.mesh import DynamicMeshes
    from adaptlps.preprocess.stages.raycast import StaticScene, raycast_scan

    pts = np.asarray(points, np.float32)
    n = len(pts)
    sem = np.asarray(semantic, np.uint8)
    T = np.eye(4) if T_target_source is None else np.asarray(T_target_source, np.float64)
    static = StaticPoints(
        pts, np.zeros(n, np.float32), sem, np.zeros(n, np.uint32), np.eye(4, dtype=np.float64)
    )
    tiles = list(
        aggregate_static_map(
            [static], np.zeros((1, 3)), map_cfg, source.min_range_m, source_sensor=source
        )
    )
    scene = StaticScene.from_tiles(tiles, ray_cfg, map_cfg.voxel_m)
    vs = raycast_scan(scene, DynamicMeshes.empty(), target, T, np.eye(4), ray_cfg.backend)
    naive = naive_projection(
        pts, np.zeros(n, np.float32), sem, np.zeros(n, np.uint32), np.linalg.inv(T), target
    )
    return {
        "virtual": vs,
        "naive": naive,
        "coverage": coverage_ratio(vs.mask, naive.mask, target, source),
        "voxels": int(sum(len(t) for t in tiles)),
    }


def ground_truth_store(root: Path, configured: Path | None = None):
    """Open a synthetic dataset's ground truth (``configured``, else root/groundtruth.zarr)."""
    path = Path(configured) if configured else Path(root) / GT_STORE
    if not path.exists():
        raise DataError(path, "no ground-truth store (fidelity needs a synthetic dataset)")
    return open_store(path)


def gt_index(gt, sequence: str, frame: int) -> int:
    """The row of (sequence, frame) in a ground-truth store."""
    names = list(gt.attrs["sequences"])
    if sequence not in names:
        raise DataError(gt.store, f"no sequence {sequence!r} in the ground truth ({names})")
    seq, frames = gt["sequence"][:], gt["frame"][:]
    hit = np.flatnonzero((seq == names.index(sequence)) & (frames == frame))
    if len(hit) == 0:
        raise DataError(gt.store, f"no frame {frame} of sequence {sequence!r}")
    return int(hit[0])


def gt_image(gt, sensor_name: str, index: int, kind: str = "ideal") -> Image:
    """The true scan of ``sensor_name`` at row ``index`` of a ground-truth store."""
    if sensor_name not in gt:
        raise DataError(
            gt.store,
            f"no ground truth for sensor {sensor_name!r}; "
            f"it has {list(gt.attrs.get('sensors', []))}",
        )
    g = gt[f"{sensor_name}/{kind}"]
    mask = g["mask"][index]
    if "range" in g:
        rng, inten = g["range"][index], g["intensity"][index]
    else:  # the store's first layout: one (5, H, W) range image per scan
        ri = g["range_image"][index]
        rng, inten = ri[0], ri[4]
    return Image(
        np.where(mask, rng, 0).astype(np.float32),
        g["semantic"][index],
        g["instance"][index],
        np.where(mask, inten, 0).astype(np.float32),
    )


def expressible_classes(fmt: str, space: str = "challenge16") -> np.ndarray:
    """(num_classes,) bool: the classes a dataset format's raw labels map to (ignore: False)."""
    from adaptlps.shared.labels import label_map

    lm = label_map(fmt, space)
    out = np.zeros(lm.space.num_classes, bool)
    out[np.unique(lm.lut[lm.lut != 255])] = True
    out[0] = False
    return out


def _restrict(image: Image, mask: np.ndarray) -> Image:
    return Image(
        np.where(mask, image.range_m, 0).astype(np.float32),
        np.where(mask, image.semantic, 0).astype(np.uint8),
        np.where(mask, image.instance, 0).astype(np.uint32),
        np.where(mask, image.intensity, 0).astype(np.float32),
    )


def format_table(rows: dict[str, dict]) -> str:
    """A plain-text table of metric rows (method -> metrics)."""
    keys = [
        "hit_iou",
        "range_error_median_m",
        "range_error_p90_m",
        "semantic_agreement",
        "instance_agreement",
        "intensity_w1",
    ]
    head = f"{'':10s}" + "".join(f"{k:>22s}" for k in keys)
    lines = [head]
    for name, m in rows.items():
        lines.append(f"{name:10s}" + "".join(f"{m[k]:22.4f}" for k in keys))
    return "\n".join(lines)


def format_fov_line(result: dict) -> str:
    """One line: the hit-mask IoU on the target beams inside the source's vertical FOV."""
    f = result["hit_iou_in_source_fov"]
    lo, hi = result["source_fov_deg"]
    return (
        f"hit_iou on the {f['beams']} of {f['of_beams']} target beams within the source's "
        f"vertical field of view ({lo:+.1f} to {hi:+.1f} deg): virtual {f['virtual']:.4f}, "
        f"naive {f['naive']:.4f}"
    )


def evaluate_pair(
    pipeline,
    pair,
    kind: str = "ideal",
    max_scans: int | None = None,
    sensor_name: str | None = None,
) -> dict:
    """Fidelity of a pair's virtual scans (and of naive re-projection) on a synthetic source.

    Runs whatever stages are missing first (through the pipeline's cache).

    Args:
        pipeline: an ``adaptlps.preprocess.runner.Pipeline``.
        pair: the PairConfig.
        kind: "ideal" or "recorded" ground truth.
        max_scans: evaluate at most this many scans per sequence (evenly spaced).
        sensor_name: the ground-truth sensor (default: the target dataset's sensor name).

    Returns:
        {"virtual": metrics, "naive": metrics, "mounting": ..., "gt_sensor": name, "against":
        {"ideal": {"virtual", "naive"}, "recorded": {...}} (both kinds the store holds; the
        top-level metrics are those of ``kind``), "return_model": whether virtual scans had
        the target's return model}.
    """
    from adaptlps.preprocess.stages.intensity import intensity_of, intensity_spec
    from adaptlps.preprocess.stages.parts import PartReader
    from adaptlps.preprocess.stages.raycast import raycast_spec, virtual_scan_of
    from adaptlps.preprocess.stages.scans import open_sequence, read_scan

    cfg = pipeline.config
    src = cfg.dataset(pair.source)
    report = pipeline.virtual_scans(pair)
    sensor = cfg.dataset(pair.target).sensor
    name = sensor_name or sensor.name
    gt = ground_truth_store(src.root, src.ground_truth)
    from adaptlps.preprocess.runner import virtual_sensor

    target = virtual_sensor(pipeline, pair)
    classes = expressible_classes(src.format, src.label_space)
    acc_v, acc_n = FidelityAccumulator(classes=classes), FidelityAccumulator(classes=classes)
    acc_vc, acc_nc = FidelityAccumulator(classes=classes), FidelityAccumulator(classes=classes)
    # The other kind of ground truth too, where the store has it: against the ideal scans a
    # return model can only lose pixels; against the recorded ones it should gain.
    other = "recorded" if kind == "ideal" else "ideal"
    if name not in gt or other not in gt[name]:
        other = None
    acc_o = {m: FidelityAccumulator(classes=classes) for m in ("virtual", "naive")}
    T_dw = gt["T_dataset_world"][:]
    for jobs in pipeline.jobs(src, pair.stages).values():
        for job in jobs:
            job = job.with_virtual_sensor(target)
            rg = PartReader(open_store(raycast_spec(job).path))
            ig = PartReader(open_store(intensity_spec(job).path))
            reader = open_sequence(src, job.sequence)
            seq_index = list(gt.attrs["sequences"]).index(job.sequence)
            picks = range(job.n_scans)
            if max_scans and job.n_scans > max_scans:
                picks = np.linspace(0, job.n_scans - 1, max_scans).round().astype(int)
            for i in picks:
                vs, _ = virtual_scan_of(rg, int(i))
                scan = read_scan(reader, int(i), src.name, job.sequence)
                row = gt_index(gt, job.sequence, scan.frame)
                truth = gt_image(gt, name, row, kind)
                virtual = Image(vs.range_m, vs.semantic, vs.instance, intensity_of(ig, int(i)))
                acc_v.add(virtual, truth)
                # Naive: the source points into the TRUE target sensor pose (the best a user can
                # do with a known mounting), in the reader's world frame.
                T_world_gt = T_dw[seq_index] @ gt[f"{name}/T_world_sensor"][row]
                T_ts = np.linalg.inv(T_world_gt) @ scan.T_world_sensor
                naive = naive_projection(
                    scan.points, scan.intensity, scan.semantic, scan.instance, T_ts, sensor
                )
                acc_n.add(naive, truth)
                if other is not None:
                    truth_o = gt_image(gt, name, row, other)
                    acc_o["virtual"].add(virtual, truth_o)
                    acc_o["naive"].add(naive, truth_o)
                # The same comparison on the pixels both methods return (their common support):
                # naive returns only where source points happen to fall, the easy pixels.
                common = virtual.mask & naive.mask
                acc_vc.add(_restrict(virtual, common), _restrict(truth, common))
                acc_nc.add(_restrict(naive, common), _restrict(truth, common))
    # The target's beams that the source sensor also covers: above its highest beam (or below
    # its lowest) a virtual scan has only what the map saw from other poses.
    lo, hi = min(src.sensor.elevations_deg), max(src.sensor.elevations_deg)
    el = np.asarray(sensor.elevations_deg)
    in_fov = (el >= lo) & (el <= hi)
    against = {
        kind: {"virtual": acc_v.metrics(), "naive": acc_n.metrics()},
    }
    if other is not None:
        against[other] = {m: a.metrics() for m, a in acc_o.items()}

    def per_row(acc):
        if acc.row_inter is None:
            return []
        return (acc.row_inter / np.maximum(acc.row_union, 1)).round(4).tolist()

    return {
        "against": against,
        "hit_iou_per_row": {"virtual": per_row(acc_v), "naive": per_row(acc_n)},
        "return_model": target.return_keep is not None,
        "classes": [n for n, c in zip(CHALLENGE16.names, classes, strict=True) if c],
        "source_fov_deg": [float(lo), float(hi)],
        "hit_iou_in_source_fov": {
            "virtual": acc_v.hit_iou_of_rows(in_fov),
            "naive": acc_n.hit_iou_of_rows(in_fov),
            "beams": int(in_fov.sum()),
            "of_beams": int(len(el)),
        },
        "virtual": acc_v.metrics(),
        "naive": acc_n.metrics(),
        "virtual_common": acc_vc.metrics(),
        "naive_common": acc_nc.metrics(),
        "mounting": report.mounting,
        "gt_sensor": name,
        "kind": kind,
    }
