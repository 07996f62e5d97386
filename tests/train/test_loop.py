import json
import math

import numpy as np
import pytest
import torch

from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.train.calibration import running_stats_kept
from adaptlps.train.checkpoint import config_of, load_checkpoint, restore_module
from adaptlps.train.config import ModelConfig, TrainConfig
from adaptlps.train.data import ShardSet, collate, compute_stats, find_stores, select_stores
from adaptlps.train.evaluate import evaluate_checkpoint, load_for_evaluation
from adaptlps.train.loop import train
from adaptlps.train.losses import panoptic_loss
from adaptlps.train.metrics import PanopticEvaluator
from adaptlps.train.model import PanopticNet
from adaptlps.train.optim import lr_at, param_groups
from adaptlps.train.postprocess import panoptic_from_outputs

TINY = ModelConfig(width=8, decoder_width=16, head_width=16)


def _cfg(out_dir, **changes):
    base = dict(
        model=TINY,
        batch_size=2,
        crop_width=128,
        epochs=2,
        steps_per_epoch=2,
        workers=0,
        progress=False,
        out_dir=str(out_dir),
        optimizer="adam",
        lr=1e-3,
    )
    return TrainConfig(**{**base, **changes})


def _weights(path):
    return load_checkpoint(path)["model"]


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def full_run(shards_dir, tmp_path_factory):
    """One uninterrupted run of 2 epochs x 2 steps (shared by the tests below)."""
    cfg = _cfg(tmp_path_factory.mktemp("full") / "run")
    return cfg, train(cfg, shards_dir)


def test_a_model_overfits_one_batch(shards_dir):
    torch.manual_seed(0)
    cfg = TrainConfig()
    stores = select_stores(cfg, shards_dir)
    stats = compute_stats(stores.train, stores.space)
    data = ShardSet(stores.train, stats, stores.space, crop_width=128, flip=False)
    batch = collate([{"source": data.load(i, np.random.default_rng(i))} for i in range(2)])[
        "source"
    ]
    model = PanopticNet(TINY, CHALLENGE16.num_classes)
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    weights, things = (
        torch.as_tensor(stats.class_weights),
        torch.as_tensor(CHALLENGE16.thing_mask()),
    )
    mask = batch["mask"].numpy()
    gt_sem = [s[m] for s, m in zip(batch["semantic"].numpy(), mask, strict=True)]
    gt_inst = [
        np.where(CHALLENGE16.thing_mask()[s], i, 0)[m]
        for s, i, m in zip(batch["semantic"].numpy(), batch["instance"].numpy(), mask, strict=True)
    ]
    pq = 0.0
    for step in range(1, 301):
        loss, _ = panoptic_loss(model(batch["image"]), batch, weights, things)
        loss.backward()
        opt.step()
        opt.zero_grad()
        if step % 20 == 0:
            model.eval()
            with torch.no_grad():
                out = model(batch["image"])
            model.train()
            sem, inst = panoptic_from_outputs(
                out["semantic_logits"],
                out["center"],
                out["offset"],
                CHALLENGE16.things,
                mask=batch["mask"],
                xyz=batch["xyz"],
            )
            ev = PanopticEvaluator(CHALLENGE16.num_classes, 0, CHALLENGE16.things, 15)
            ev.add(
                [s[m] for s, m in zip(sem.numpy(), mask, strict=True)],
                [i[m] for i, m in zip(inst.numpy(), mask, strict=True)],
                gt_sem,
                gt_inst,
            )
            result = ev.compute()["present"]
            pq, pq_th = result["PQ"], result["PQ_th"]
            if pq > 0.9 and pq_th > 0.9:
                break
    # Things too: every car and pedestrian of the batch segmented (the instance branch learns).
    assert pq > 0.9 and pq_th > 0.9, f"PQ {pq:.3f}, PQ_th {pq_th:.3f} after {step} steps"
    print(f"overfit: PQ {pq:.3f}, PQ_th {pq_th:.3f} after {step} steps")


def test_two_seeded_runs_give_identical_weights(full_run, shards_dir, tmp_path):
    cfg, result = full_run
    again = train(_cfg(tmp_path / "again"), shards_dir)
    assert _same(_weights(result.out_dir / "last.pt"), _weights(again.out_dir / "last.pt"))
    other = train(_cfg(tmp_path / "other", seed=1, epochs=1), shards_dir)
    assert not _same(_weights(result.out_dir / "last.pt"), _weights(other.out_dir / "last.pt"))


def test_resume_continues_the_same_run(full_run, shards_dir, tmp_path):
    cfg, result = full_run
    out = tmp_path / "split"
    partial = train(_cfg(out), shards_dir, stop_at_step=3)  # past epoch 1's evaluation, mid epoch 2
    assert partial.step == 3 and load_checkpoint(out / "last.pt")["step"] == 3
    resumed = train(_cfg(out, workers=1), shards_dir, resume=True)  # workers may change
    assert resumed.step == result.step == 4
    a, b = load_checkpoint(result.out_dir / "last.pt"), load_checkpoint(out / "last.pt")
    assert _same(a["model"], b["model"])
    assert all(
        torch.equal(x, y)
        for x, y in zip(_tensors(a["optimizer"]), _tensors(b["optimizer"]), strict=True)
    )
    assert [h["source_val"]["PQ"] for h in a["history"]] == [
        h["source_val"]["PQ"] for h in b["history"]
    ]
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2]


def _tensors(state):
    if isinstance(state, torch.Tensor):
        return [state]
    if isinstance(state, dict):
        return [t for k in sorted(state, key=str) for t in _tensors(state[k])]
    if isinstance(state, list | tuple):
        return [t for v in state for t in _tensors(v)]
    return []


def test_checkpoint_round_trip_and_evaluation(full_run, shards_dir):
    cfg, result = full_run
    state = load_checkpoint(result.out_dir / "last.pt")
    assert config_of(state) == cfg and state["step"] == 4 and state["epoch"] == 2
    assert {s["role"] for s in state["stores"]} == {"virtual", "target"}
    assert all("provenance" in s and s["n_scans"] > 0 for s in state["stores"])
    model = PanopticNet(cfg.model, state["num_classes"])
    restore_module(model, state["model"], "model", "last.pt")
    assert _same(model.state_dict(), state["model"])
    evaluated = evaluate_checkpoint(result.out_dir / "last.pt", shards_dir, calibration="none")
    logged = state["history"][-1]["target_val"]
    assert evaluated["metrics"]["PQ"] == pytest.approx(logged["PQ"], abs=1e-12)
    assert evaluated["metrics"]["mIoU"] == pytest.approx(logged["mIoU"], abs=1e-12)
    assert (result.out_dir / "best.pt").is_file() and (result.out_dir / "result.json").is_file()
    # The commit that trained it (what a benchmark report cites).
    assert json.loads((result.out_dir / "result.json").read_text())["git_sha"]


def test_checkpoint_from_another_config_is_refused(full_run, shards_dir):
    cfg, result = full_run
    other = _cfg(result.out_dir.parent / "run", model=ModelConfig(width=16), lr=2e-3)
    with pytest.raises(
        ConfigError, match=r"another config \(lr: .*model.width: checkpoint 8, now 16"
    ):
        train(other, shards_dir, resume=True)
    with pytest.raises(ConfigError, match="already holds a run"):
        train(cfg, shards_dir)
    net = PanopticNet(ModelConfig(width=16), 17)
    with pytest.raises(ConfigError, match="does not fit"):
        restore_module(net, _weights(result.out_dir / "last.pt"), "model", "last.pt")


def test_a_checkpoint_that_predates_a_key_resumes_at_its_default(full_run):
    from adaptlps.train.checkpoint import check_same_run

    cfg, result = full_run
    state = load_checkpoint(result.out_dir / "last.pt")
    del state["config"]["curve_every"]  # as written before the key existed
    check_same_run(state, cfg, "last.pt")
    with pytest.raises(ConfigError, match="curve_every: checkpoint 0, now 7"):
        check_same_run(state, _cfg(cfg.out_dir, curve_every=7), "last.pt")


def test_bad_checkpoint_files(tmp_path):
    with pytest.raises(DataError, match="no checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="not a readable checkpoint: not a torch file"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save(
        {"format": "adaptlps.checkpoint/1", "model": {"w": torch.zeros(1000)}}, tmp_path / "a.pt"
    )
    (tmp_path / "cut.pt").write_bytes((tmp_path / "a.pt").read_bytes()[:600])
    with pytest.raises(DataError, match="truncated or damaged") as err:
        load_checkpoint(tmp_path / "cut.pt")
    assert "\n" not in str(err.value)  # one line, not torch's page of advice
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(DataError, match="not an adaptlps checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_early_stopping_after_patience(shards_dir, tmp_path, monkeypatch):
    # Every evaluation scores the same: none after the first improves.
    flat = dict.fromkeys(("PQ", "SQ", "RQ", "mIoU", "PQ_dagger", "PQ_th", "PQ_st"), 0.5)
    monkeypatch.setattr("adaptlps.train.evaluate.evaluate", lambda *a, **k: dict(flat))
    cfg = _cfg(tmp_path / "es", epochs=6, steps_per_epoch=1, patience=2)
    result = train(cfg, shards_dir)
    assert result.stopped_early and result.epoch == 3 and result.best_epoch == 1
    assert len(result.history) == 3
    again = train(cfg, shards_dir, resume=True)  # a stopped run stays stopped
    assert again.stopped_early and again.step == 3


def test_lr_schedules():
    sgd = TrainConfig(steps=100, lr_milestones=(0.5, 0.75))
    assert [lr_at(sgd, s, 100, 10) for s in (0, 49, 50, 75)] == pytest.approx(
        [0.07, 0.07, 0.007, 0.0007]
    )
    adam = TrainConfig(optimizer="adam")
    assert lr_at(adam, 25, 100, 10) == pytest.approx(1e-4 * 0.99**2)
    warm = TrainConfig(warmup_steps=4)
    assert lr_at(warm, 0, 100, 10) == pytest.approx(0.07 / 4)
    cos = TrainConfig(optimizer="adamw", lr_schedule="cosine", warmup_steps=10, lr_final=0.1)
    lrs = [lr_at(cos, s, 110, 10) for s in range(110)]
    assert lrs[0] == pytest.approx(2e-3 / 10) and lrs[10] == pytest.approx(2e-3)
    assert lrs[60] == pytest.approx(2e-3 * 0.55) and lrs[-1] == pytest.approx(2e-4, rel=1e-2)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:], strict=False))  # falls after warm-up


def test_oracle_and_raw_source_runs(shards_dir, tmp_path):
    oracle = train(
        _cfg(tmp_path / "oracle", method="oracle", epochs=1, steps_per_epoch=1), shards_dir
    )
    assert oracle.history and "target_val" in oracle.history[-1]
    # The oracle trains on the target's labelled scans and selects on them (the only method
    # allowed to); the others select on source validation.
    record = json.loads((tmp_path / "oracle" / "metrics.jsonl").read_text().splitlines()[-1])
    assert record["select"]["metric"] == "target_val/PQ"
    assert record["select"]["value"] == record["target_val"]["PQ"]
    state = load_checkpoint(tmp_path / "oracle" / "last.pt")
    assert [s["role"] for s in state["stores"] if s["split"] == "train"] == ["target"]
    raw = train(
        _cfg(tmp_path / "raw", source="source", semantic_only=True, epochs=1, steps_per_epoch=1),
        shards_dir,
    )
    # trained on 64-row source scans, evaluated on 32-row target scans (fully convolutional)
    raw_cfg = config_of(load_checkpoint(tmp_path / "raw" / "last.pt"))
    assert [s.role for s in select_stores(raw_cfg, shards_dir).train] == ["source"]
    record = json.loads((tmp_path / "raw" / "metrics.jsonl").read_text().splitlines()[-1])
    assert record["select"]["metric"] == "source_val/PQ"
    assert "target_val" in raw.history[-1] and set(raw.history[-1]["train"]) == {
        "ce",
        "lovasz",
        "task",
    }
    # val_target = false: the source's validation scans only after each epoch (make demo).
    quiet = train(
        _cfg(tmp_path / "quiet", val_target=False, epochs=1, steps_per_epoch=1), shards_dir
    )
    assert "source_val" in quiet.history[-1] and "target_val" not in quiet.history[-1]


def test_adapter_and_calibration_in_the_loop(shards_dir, tmp_path, monkeypatch):
    # The real adapter (AdaptLPS: IMN + MS-FSOT) and the real PDC-Lite, observed, not replaced.
    from adaptlps.train import adapt, evaluate

    calls = {"progress": [], "calibrated": []}
    loss = adapt.Adapter.loss

    def observed_loss(self, src_out, tgt_out, src_batch, tgt_batch, progress):
        calls["progress"].append(progress)
        assert "image" in tgt_batch and set(src_out["features"]) == {4, 8, 16, 32}
        return loss(self, src_out, tgt_out, src_batch, tgt_batch, progress=progress)

    recalibrate = evaluate.recalibrate_bn

    def observed_recalibrate(model, batches, mode):
        calls["calibrated"].append((mode, len(batches.shards)))
        return recalibrate(model, batches, mode=mode)

    monkeypatch.setattr(adapt.Adapter, "loss", observed_loss)
    monkeypatch.setattr(evaluate, "recalibrate_bn", observed_recalibrate)
    cfg = _cfg(
        tmp_path / "adapt", method="adaptlps", pdc_lite=True, target_bn="batch", imn_lr_scale=10.0
    )
    result = train(cfg, shards_dir)
    assert calls["progress"] == [0.0, 0.25, 0.5, 0.75]
    assert calls["calibrated"] == [("first", 8), ("first", 8)]  # target/train, per evaluation
    state = load_checkpoint(tmp_path / "adapt" / "last.pt")
    initial = adapt.build_adapter(cfg, PanopticNet(TINY, CHALLENGE16.num_classes))
    moved = [
        k
        for k, v in initial.state_dict().items()
        if v.is_floating_point() and not torch.equal(v, state["adapter"][k])
    ]
    assert any(k.startswith("imn.") for k in moved)  # the adapter's parameters were optimised
    assert {"ot", "imn", "adapt"} <= set(result.history[-1]["train"])
    curve = result.history[-1]["train_curve"]  # a point per step at 2 steps per epoch
    assert [p["step"] for p in curve] == [3, 4] and all("ot" in p for p in curve)
    assert {"ot", "imn", "ot_mass", "learned"} <= set(result.learning["adaptation"])


def test_virtual_scans_are_evaluated_as_the_run_selected_on_them(shards_dir, tmp_path):
    # role "virtual" reads the run's own virtual stores, without the target adapter (IMN maps
    # target intensities): its PQ is the run's logged source_val. With PDC-Lite it recalibrates
    # on the virtual training scans (PDC-Lite's control).
    cfg = _cfg(
        tmp_path / "run",
        method="adaptlps",
        epochs=1,
        steps_per_epoch=1,
        pdc_lite=True,
        target_bn="batch",
    )
    result = train(cfg, shards_dir)
    ckpt = result.out_dir / "last.pt"
    assert load_for_evaluation(ckpt, shards_dir, "none", "target").adapter is not None
    assert load_for_evaluation(ckpt, shards_dir, "none", "virtual").adapter is None
    plain = evaluate_checkpoint(ckpt, shards_dir, calibration="none", role="virtual")
    logged = load_checkpoint(ckpt)["history"][-1]["source_val"]
    assert plain["metrics"]["PQ"] == pytest.approx(logged["PQ"], abs=1e-12)
    assert plain["metrics"]["mIoU"] == pytest.approx(logged["mIoU"], abs=1e-12)
    control = evaluate_checkpoint(ckpt, shards_dir, calibration="pdc-lite", role="virtual")
    assert control["calibration"] == "pdc-lite" and control["role"] == "virtual"
    assert control["metrics"]["scans"] == plain["metrics"]["scans"]
    with pytest.raises(ConfigError, match="own virtual stores"):
        load_for_evaluation(ckpt, shards_dir, "none", "virtual", dataset="kitti")


@pytest.mark.parametrize("backward", [True, False])
def test_target_backward_switch(shards_dir, tmp_path, monkeypatch, backward):
    # Without the target backward pass the target features carry no graph, yet the adaptation
    # loss still trains the network (through the source features) and IMN (its own loss).
    from adaptlps.train import adapt

    seen = []
    loss = adapt.Adapter.loss

    def observed_loss(self, src_out, tgt_out, src_batch, tgt_batch, progress):
        seen.append((tgt_out["features"][4].requires_grad, src_out["features"][4].requires_grad))
        return loss(self, src_out, tgt_out, src_batch, tgt_batch, progress=progress)

    monkeypatch.setattr(adapt.Adapter, "loss", observed_loss)
    cfg = _cfg(tmp_path / "run", method="adaptlps", epochs=1, target_backward=backward)
    result = train(cfg, shards_dir)
    assert seen == [(backward, True)] * 2
    assert result.history[-1]["train"]["ot"] > 0
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    initial = torch.load(tmp_path / "run" / "initial.pt", weights_only=True)
    assert not _same(initial, state["model"])


@pytest.mark.parametrize("method", ["adaptlps", "gca", "udabp"])
def test_fewer_target_scans_than_source_scans_a_step(shards_dir, tmp_path, monkeypatch, method):
    from adaptlps.train import adapt

    seen = []
    loss = adapt.Adapter.loss

    def observed_loss(self, src_out, tgt_out, src_batch, tgt_batch, progress):
        seen.append((src_batch["image"].shape[0], tgt_batch["image"].shape[0]))
        seen.append((src_out["features"][4].shape[0], tgt_out["features"][4].shape[0]))
        return loss(self, src_out, tgt_out, src_batch, tgt_batch, progress=progress)

    monkeypatch.setattr(adapt.Adapter, "loss", observed_loss)
    cfg = _cfg(tmp_path / "run", method=method, epochs=1, target_batch_size=1)
    result = train(cfg, shards_dir)
    assert seen == [(2, 1)] * 4  # two steps, each: the batches, the features
    logged = result.history[-1]["train"]
    assert all(math.isfinite(v) for v in logged.values())
    with pytest.raises(ConfigError, match="target_batch_size"):
        _cfg(tmp_path / "bad", method=method, target_batch_size=3)


@pytest.mark.parametrize("where", ["evaluation", "training"])
def test_pdc_lite_calibrates_on_target_images_never_their_labels(
    full_run, shards_dir, tmp_path, monkeypatch, where
):
    import adaptlps.train.data as data_module

    read, real_group = [], data_module._group

    class Array:  # an array of a store that records each read of its values
        def __init__(self, array, path, name):
            self.array, self.where, self.nbytes = array, (path, name), array.nbytes
            self.shape = array.shape

        def __getitem__(self, index):
            read.append(self.where)
            return self.array[index]

    class Recording:  # a store's group whose arrays record their reads
        def __init__(self, path):
            self.group, self.path = real_group(path), str(path)

        def __contains__(self, name):
            return name in self.group

        def __getitem__(self, name):
            return Array(self.group[name], self.path, name)

    monkeypatch.setattr(data_module, "MEMORY_STORE_MB", 0)  # every read through the group
    monkeypatch.setattr(data_module, "_group", Recording)
    if where == "evaluation":
        path = f"{full_run[0].out_dir}/last.pt"
        assert load_for_evaluation(path, shards_dir, "pdc-lite", "target").calibration == "pdc-lite"
    else:  # an adapting run's PDC-Lite at each epoch's target evaluation, and its target batches
        cfg = _cfg(tmp_path / "run", method="adaptlps", epochs=1, pdc_lite=True, target_bn="batch")
        assert cfg.calibrates
        train(cfg, shards_dir)
    calibration = {name for path, name in read if "target" in path and "train" in path}
    assert "range_image" in calibration and not calibration & {"semantic", "instance"}


def test_pdc_reads_the_calibration_scans_once_when_they_fit_in_memory(
    full_run, shards_dir, monkeypatch
):
    # PDC passes over the calibration scans once per batch-norm layer. Held in memory after the
    # first pass they give the same statistics as reading the store every pass.
    import adaptlps.train.evaluate as evaluate_module
    from adaptlps.train.calibration import batch_norm_layers

    reads, real_loader = [], evaluate_module.calibration_loader

    def counting_loader(*args, **kwargs):
        reads.append(1)
        return real_loader(*args, **kwargs)

    monkeypatch.setattr(evaluate_module, "calibration_loader", counting_loader)
    path = f"{full_run[0].out_dir}/last.pt"
    models, counts = {}, {}
    for name, budget in (("cached", evaluate_module.CALIBRATION_CACHE_BYTES), ("streamed", 0)):
        monkeypatch.setattr(evaluate_module, "CALIBRATION_CACHE_BYTES", budget)
        reads.clear()
        models[name] = load_for_evaluation(path, shards_dir, "pdc", "target").model
        counts[name] = len(reads)
    layers = len(batch_norm_layers(models["cached"]))
    # One read to find the layers' order, then one per layer when streamed, one when cached.
    assert layers > 2 and counts == {"cached": 2, "streamed": 1 + layers}
    cached, streamed = models["cached"].state_dict(), models["streamed"].state_dict()
    assert cached.keys() == streamed.keys()
    assert all(torch.equal(cached[k], streamed[k]) for k in cached)


def test_init_from_starts_a_fresh_run_from_a_trained_model(full_run, shards_dir, tmp_path):
    cfg, _ = full_run
    source = load_checkpoint(f"{cfg.out_dir}/last.pt")
    # Adam at lr 1e-30 moves no float32 weight, so the fine-tuned run keeps the initial weights;
    # a fresh run from scratch does not have them.
    tuned = _cfg(tmp_path / "tuned", init_from=f"{cfg.out_dir}/last.pt", lr=1e-30, epochs=1)
    train(tuned, shards_dir)
    after = load_checkpoint(tmp_path / "tuned/last.pt")
    conv = [k for k in source["model"] if k.endswith("weight") and source["model"][k].ndim == 4]
    assert all(torch.equal(source["model"][k], after["model"][k]) for k in conv)
    assert after["step"] == 2 and after["data_stats"] == source["data_stats"]
    with pytest.raises(DataError, match="no checkpoint"):
        train(_cfg(tmp_path / "bad", init_from=str(tmp_path / "none.pt")), shards_dir)


def test_target_batches_leave_the_running_statistics_alone():
    torch.manual_seed(0)
    model = PanopticNet(TINY, CHALLENGE16.num_classes).train()
    model(torch.randn(2, 5, 16, 64))
    stats = lambda: {k: v.clone() for k, v in model.state_dict().items() if "running" in k}  # noqa: E731
    counts = lambda: [m.num_batches_tracked.item() for m in model.bn_layers()]  # noqa: E731
    before, n_before = stats(), counts()
    target = torch.randn(2, 5, 16, 64) * 3 + 1
    with running_stats_kept(model, True):
        out = model(target)
    out["semantic_logits"].sum().backward()  # the graph is intact
    assert _same(stats(), before) and counts() == n_before
    assert all(m.momentum == 0.1 for m in model.bn_layers())
    with torch.no_grad():  # the target batch was normalised with its own statistics
        again = model(target)["semantic_logits"]
    assert torch.allclose(again, out["semantic_logits"], atol=1e-5)
    with running_stats_kept(model, False):
        model(target)
    assert not _same(stats(), before)


def test_source_regime_normalises_target_batches_as_evaluation_does():
    from adaptlps.train.calibration import target_batch_norm

    torch.manual_seed(0)
    model = PanopticNet(TINY, CHALLENGE16.num_classes).train()
    model(torch.randn(2, 5, 16, 64))
    stats = lambda: {k: v.clone() for k, v in model.state_dict().items() if "running" in k}  # noqa: E731
    before = stats()
    target = torch.randn(2, 5, 16, 64) * 3 + 1
    with target_batch_norm(model, None, "source"):
        out = model(target)
    out["semantic_logits"].sum().backward()  # gradients pass the fixed affine maps
    assert _same(stats(), before)
    assert all(m.training for m in model.bn_layers())  # back in training mode
    with torch.no_grad():
        evaluated = model.eval()(target)["semantic_logits"]
        batch = model.train()(target)["semantic_logits"]
    assert torch.allclose(evaluated, out["semantic_logits"], atol=1e-5)
    assert not torch.allclose(batch, out["semantic_logits"], atol=1e-3)


def test_imn_gets_its_own_learning_rate():
    from adaptlps.train.adapt import build_adapter

    cfg = TrainConfig(method="adaptlps", model=TINY, imn_lr_scale=7.0)
    model = PanopticNet(TINY, CHALLENGE16.num_classes)
    adapter = build_adapter(cfg, model)
    groups = param_groups(cfg, model, adapter)
    assert [g["lr_scale"] for g in groups] == [1.0, 7.0]
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in adapter.imn.parameters()}
    every = [id(p) for g in groups for p in g["params"]]
    assert (
        len(every)
        == len(set(every))
        == len(list(model.parameters())) + len(list(adapter.parameters()))
    )
    assert len(param_groups(TrainConfig(model=TINY), model, None)) == 1


@pytest.mark.slow  # 300 training steps: about a minute on two cores
def test_the_offset_head_beats_the_zero_predictor_on_unseen_scans(
    shards_dir, tmp_path, write_store
):
    # Metric offsets are regressable: after a short training the offsets of held-out scans are
    # at least twice as close to their instance centres as predicting zero (the old pixel
    # offsets at 0.1 weight were no better than zero).
    torch.manual_seed(0)
    cfg = TrainConfig()
    stores = select_stores(cfg, shards_dir)
    stats = compute_stats(stores.train, stores.space)
    train_set = ShardSet(stores.train, stats, stores.space, crop_width=128)
    held_out = write_store(tmp_path / "held_out.zarr", "virtual", "val", 12, seed=11)
    val_set = ShardSet(find_stores(cfg, tmp_path, "virtual", "val"), stats, stores.space)
    assert val_set.stores[0].path == held_out
    model = PanopticNet(TINY, CHALLENGE16.num_classes)
    opt = torch.optim.AdamW(model.parameters(), 5e-3)
    weights = torch.as_tensor(stats.class_weights)
    things = torch.as_tensor(CHALLENGE16.thing_mask())
    rng = np.random.default_rng(0)
    for _ in range(300):
        picks = rng.choice(len(train_set), 4)
        batch = collate([{"source": train_set.load(int(i), rng)} for i in picks])["source"]
        loss, _ = panoptic_loss(model(batch["image"]), batch, weights, things)
        loss.backward()
        opt.step()
        opt.zero_grad()
    model.eval()
    val = collate([{"source": val_set.load(i)} for i in range(len(val_set))])["source"]
    with torch.no_grad():
        offset = model(val["image"])["offset"]
    on = (things[val["semantic"]] & (val["instance"] > 0) & val["mask"]).unsqueeze(1)
    err = ((offset - val["offset"]).abs().sum(1, keepdim=True)[on]).mean()
    zero = (val["offset"].abs().sum(1, keepdim=True)[on]).mean()
    assert err < 0.5 * zero, f"offset error {err:.3f} m against {zero:.3f} m for zero"


def test_udabp_domain_classifier_gets_its_own_learning_rate():
    from adaptlps.train.adapt import build_adapter

    cfg = TrainConfig(method="udabp", model=TINY, imn=False, udabp_lr_scale=5.0)
    model = PanopticNet(TINY, CHALLENGE16.num_classes)
    adapter = build_adapter(cfg, model)
    groups = param_groups(cfg, model, adapter)
    assert [g["lr_scale"] for g in groups] == [1.0, 5.0]
    heads = {id(p) for p in adapter.domain_heads.parameters()}
    assert heads and {id(p) for p in groups[1]["params"]} == heads
    every = [id(p) for g in groups for p in g["params"]]
    assert len(every) == len(set(every)) == len(list(model.parameters())) + len(heads)
