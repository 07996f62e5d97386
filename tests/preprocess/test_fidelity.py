import numpy as np
import pipeline_world
import pytest
from pipeline_world import SRC_FRAMES, config_text

from adaptlps.preprocess import fidelity as F
from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.runner import Pipeline, virtual_sensor
from adaptlps.preprocess.stages.intensity import intensity_of, intensity_spec
from adaptlps.preprocess.stages.raycast import raycast_spec, virtual_scan_of
from adaptlps.preprocess.stages.scans import open_sequence
from adaptlps.shared.labels import label_map
from adaptlps.shared.sensors import preset
from adaptlps.shared.store import open_store


def img(r, s, i, t):
    return F.Image(
        np.asarray(r, np.float32),
        np.asarray(s, np.uint8),
        np.asarray(i, np.uint32),
        np.asarray(t, np.float32),
    )


def test_metrics_known_answer():
    truth = img([[1.0, 2.0, 0.0, 4.0]], [[11, 4, 0, 15]], [[0, 7, 0, 0]], [[0.1, 0.2, 0.0, 0.3]])
    pred = img([[1.1, 2.0, 3.0, 0.0]], [[11, 4, 4, 0]], [[0, 3, 3, 0]], [[0.1, 0.2, 0.3, 0.0]])
    acc = F.FidelityAccumulator()
    acc.add(pred, truth)
    m = acc.metrics()
    assert m["hit_iou"] == pytest.approx(2 / 4)  # both: 2 pixels; either: 4
    assert m["range_error_median_m"] == pytest.approx(0.05, abs=1e-6)
    assert m["semantic_agreement"] == 1.0
    assert m["instance_agreement"] == 1.0  # pred id 3 maps onto true id 7
    assert m["intensity_w1"] == pytest.approx(0.0)  # {0.1, 0.2, 0.3} on both sides
    assert acc.hit_iou_of_rows(np.array([True])) == pytest.approx(2 / 4)

    # Two rows: the first is the pair above, the second predicts the truth exactly.
    def stack(top, bottom):
        return F.Image(
            *(np.r_[getattr(top, f), getattr(bottom, f)] for f in F.Image.__annotations__)
        )

    two = F.FidelityAccumulator()
    two.add(stack(pred, truth), stack(truth, truth))
    assert two.hit_iou_of_rows(np.array([False, True])) == pytest.approx(1.0)
    assert two.hit_iou_of_rows(np.array([True, False])) == pytest.approx(2 / 4)
    assert two.metrics()["hit_iou"] == pytest.approx(5 / 7)
    pred.intensity[0, 2] = 0.6
    acc = F.FidelityAccumulator()
    acc.add(pred, truth)
    assert acc.metrics()["intensity_w1"] == pytest.approx(0.1, abs=1e-6)  # one third moved 0.3


def test_naive_projection_puts_points_in_their_pixels():
    s = preset("hdl32")
    d = s.ray_directions()[[5, 20], [100, 700]]
    pts = (d * [[10.0], [20.0]]).astype(np.float32)
    out = F.naive_projection(
        pts,
        np.array([0.3, 0.6], np.float32),
        np.array([11, 15], np.uint8),
        np.array([0, 0], np.uint32),
        np.eye(4),
        s,
    )
    assert out.mask.sum() == 2
    assert out.range_m[5, 100] == pytest.approx(10.0) and out.semantic[20, 700] == 15


def test_virtual_scans_beat_naive_reprojection_on_the_test_world(tmp_path, world_roots):
    (tmp_path / "pipelines.toml").write_text(
        config_text(world_roots["src"], world_roots["tgt"], tmp_path)
    )
    cfg = load_config(tmp_path / "pipelines.toml")
    p = Pipeline(cfg, progress=False)
    pair = cfg.pair()
    p.virtual_scans(pair)
    job = p.jobs(cfg.dataset("a"), pair.stages)["train"][0].with_virtual_sensor(
        virtual_sensor(p, pair)
    )
    rays, inten = open_store(raycast_spec(job).path), open_store(intensity_spec(job).path)
    reader = open_sequence(cfg.dataset("a"), "00")
    lm = label_map("semantickitti")
    tsensor = preset("hdl32")
    ego = pipeline_world.trajectory(SRC_FRAMES)
    acc_v, acc_n = F.FidelityAccumulator(), F.FidelityAccumulator()
    for i in range(SRC_FRAMES):
        T_gt = ego[i] @ tsensor.T_level_sensor()
        g = pipeline_world.render(pipeline_world.make_world(i), tsensor, T_gt)
        truth = img(
            g["range_image"],
            lm(g["label_image"].ravel()).reshape(tsensor.shape),
            g["instance_image"],
            g["intensity_image"],
        )
        vs, _ = virtual_scan_of(rays, i)
        acc_v.add(img(vs.range_m, vs.semantic, vs.instance, intensity_of(inten, i)), truth)
        scan = reader[i]
        acc_n.add(
            F.naive_projection(
                scan.points,
                scan.intensity,
                scan.semantic,
                scan.instance,
                np.linalg.inv(T_gt) @ scan.T_world_sensor,
                tsensor,
            ),
            truth,
        )
    v, n = acc_v.metrics(), acc_n.metrics()
    assert v["hit_iou"] > n["hit_iou"] + 0.1
    assert v["range_error_median_m"] < 0.01 < n["range_error_median_m"]
    assert v["range_error_p90_m"] < n["range_error_p90_m"]
    assert v["semantic_agreement"] > max(0.98, n["semantic_agreement"])
    assert v["instance_agreement"] > 0.9
