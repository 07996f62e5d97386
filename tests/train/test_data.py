import numpy as np
import pytest
import torch

from adaptlps.shared.errors import ConfigError, DataError
from adaptlps.shared.labels import CHALLENGE16
from adaptlps.train.config import TrainConfig
from adaptlps.train.data import (
    DataStats,
    PairedDataset,
    RunSampler,
    ShardSet,
    calibration_loader,
    calibration_set,
    collate,
    compute_stats,
    from_local,
    instance_targets,
    select_stores,
    target_training_set,
)

CAR = CHALLENGE16.index("car")


def test_select_stores_by_attrs(shards_dir):
    s = select_stores(TrainConfig(), shards_dir)
    assert [i.role for i in s.train] == ["virtual"] and s.train[0].split == "train"
    assert [i.path.name for i in s.source_val] == ["virtual_val.zarr"]
    assert [i.path.name for i in s.target_val] == ["target_val.zarr"]
    raw = select_stores(TrainConfig(source="source"), shards_dir)
    assert (
        raw.train[0].path.name == "source_train.zarr"
        and raw.source_val[0].path.name == "source_val.zarr"
    )
    oracle = select_stores(TrainConfig(method="oracle"), shards_dir)
    assert oracle.train[0].path.name == "target_train.zarr"


def test_different_label_spaces_are_refused(tmp_path, write_store):
    write_store(tmp_path / "v.zarr", "virtual", "train", 2, seed=1)
    write_store(tmp_path / "t.zarr", "target", "train", 2, seed=2, label_space="sem13")
    with pytest.raises(DataError, match="different label spaces"):
        select_stores(TrainConfig(method="adaptlps"), tmp_path)
    (tmp_path / "one").mkdir()
    write_store(tmp_path / "one" / "v.zarr", "virtual", "train", 2, seed=1)
    with pytest.raises(ConfigError, match="label space 'challenge16' but label_space='sem13'"):
        select_stores(TrainConfig(label_space="sem13"), tmp_path / "one")


def test_store_without_attrs_is_named(tmp_path, write_store):
    write_store(tmp_path / "virtual_train.zarr", "virtual", "train", 2, seed=1, attrs=False)
    with pytest.raises(DataError, match=r"virtual_train.zarr \(no shard attrs\)"):
        select_stores(TrainConfig(), tmp_path)


def test_empty_store_and_empty_folder(tmp_path, write_store):
    with pytest.raises(DataError, match="no shard stores"):
        select_stores(TrainConfig(), tmp_path)
    write_store(tmp_path / "virtual_train.zarr", "virtual", "train", 0, seed=1)
    with pytest.raises(DataError, match="holds no scans"):
        select_stores(TrainConfig(), tmp_path)


def test_stores_of_several_datasets_are_chosen_by_name(tmp_path, write_store):
    for src, tgt in (("kitti", "nuscenes"), ("kitti", "pandaset")):
        pair = (src, tgt)
        write_store(
            tmp_path / f"{src}-to-{tgt}" / "v.zarr", "virtual", "train", 2, 1, datasets=pair
        )
        write_store(tmp_path / f"{src}-to-{tgt}" / "vv.zarr", "virtual", "val", 1, 2, datasets=pair)
        write_store(tmp_path / tgt / "t.zarr", "target", "train", 2, seed=3, datasets=pair)
        write_store(tmp_path / tgt / "tv.zarr", "target", "val", 1, seed=4, datasets=pair)
    with pytest.raises(ConfigError, match="kitti-to-nuscenes, kitti-to-pandaset.*target_dataset"):
        select_stores(TrainConfig(method="adaptlps"), tmp_path)
    s = select_stores(TrainConfig(method="adaptlps", target_dataset="pandaset"), tmp_path)
    assert {i.path.parent.name for i in s.all()} == {"kitti-to-pandaset", "pandaset"}
    oracle = select_stores(TrainConfig(method="oracle", target_dataset="nuscenes"), tmp_path)
    assert oracle.train[0].path.parent.name == "nuscenes"
    with pytest.raises(DataError, match="no source/train shard store .*of source_dataset='waymo'"):
        select_stores(TrainConfig(source_dataset="waymo"), tmp_path)


def test_pose_correction_must_match(tmp_path, write_store):
    write_store(tmp_path / "v.zarr", "virtual", "train", 2, seed=1, pose_corrected=False)
    with pytest.raises(ConfigError, match="pose_corrected=false"):
        select_stores(TrainConfig(), tmp_path)
    assert select_stores(TrainConfig(pose_corrected=False), tmp_path).train


def test_instance_targets_known_answer():
    sem = np.zeros((6, 8), np.int64)
    inst = np.zeros((6, 8), np.int64)
    sem[1:4, 2:5], inst[1:4, 2:5] = CAR, 7  # a 3x3 car centred at (2, 3)
    sem[5, :] = CHALLENGE16.index("manmade")
    mask = np.ones((6, 8), bool)
    center, offset = instance_targets(sem, inst, mask, CHALLENGE16.thing_mask(), sigma=1.0)
    assert center[0, 2, 3] == pytest.approx(1.0) and center.argmax() == 2 * 8 + 3
    assert center[0, 2, 4] == pytest.approx(np.exp(-0.5))
    assert offset[:, 1, 2].tolist() == [1.0, 1.0] and offset[:, 3, 4].tolist() == [-1.0, -1.0]
    assert (offset[:, 5] == 0).all() and (offset[:, 0] == 0).all()
    mask[:] = False
    center, offset = instance_targets(sem, inst, mask, CHALLENGE16.thing_mask(), 1.0)
    assert center.max() == 0 and offset.max() == 0


def test_centre_sigma_grows_with_the_instance_when_scaled():
    sem = np.zeros((12, 40), np.int64)
    inst = np.zeros((12, 40), np.int64)
    sem[2:11, 2:35], inst[2:11, 2:35] = CAR, 1  # 9 x 33 pixels centred at (6, 18)
    sem[4:6, 36:38], inst[4:6, 36:38] = CAR, 2  # 4 pixels
    mask = np.ones((12, 40), bool)
    things = CHALLENGE16.thing_mask()
    fixed, _ = instance_targets(sem, inst, mask, things, 1.0)
    scaled, _ = instance_targets(sem, inst, mask, things, 1.0, sigma_scale=0.25)
    big = 0.25 * np.sqrt(9 * 33)  # 4.3 px
    assert fixed[0, 6, 18 + 4] == pytest.approx(np.exp(-8.0))
    assert scaled[0, 6, 18 + 4] == pytest.approx(np.exp(-16 / (2 * big**2)))
    assert scaled[0, 6, 18] == pytest.approx(1.0)
    # the small car keeps the smallest sigma (0.25 x 2 < 1): the same peak either way
    assert scaled[0, 5, 36:38].tolist() == fixed[0, 5, 36:38].tolist()


def test_normalisation_flip_and_crop(shards_dir):
    stores = select_stores(TrainConfig(), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    full = ShardSet(stores.train, stats, stores.space)
    a = full.load(0)
    valid = a["mask"]
    assert a["image"].shape == (5, 32, 256) and (a["image"][:, ~valid] == 0).all()
    assert np.abs(a["image"][:, valid].mean(1)).max() < 0.5  # standardised by the store's stats
    assert (
        stats.class_weights[0] == 0
        and stats.class_weights[CAR] > stats.class_weights[CHALLENGE16.index("manmade")]
    )
    crop = ShardSet(stores.train, stats, stores.space, crop_width=100, flip=False)
    starts = set()
    for seed in range(4):
        b = crop.load(0, np.random.default_rng(seed))
        assert b["image"].shape == (5, 32, 100) and b["center"].shape == (1, 32, 100)
        # the crop is a window of 100 consecutive columns of the full scan
        windows = [
            c0
            for c0 in range(257 - 100)
            if np.array_equal(a["semantic"][:, c0 : c0 + 100], b["semantic"])
        ]
        assert windows
        starts.add(windows[0])
    assert len(starts) > 1


def test_calibration_batches_are_the_training_crops_of_every_scan(shards_dir):
    # Batch norm is recalibrated on the population the network was trained on: the run's crops
    # and flips of every scan, about one scan's width of crops per scan, fixed by the seed.
    cfg = TrainConfig(crop_width=100)
    stores = select_stores(cfg, shards_dir)
    stats = compute_stats(stores.train, stores.space)
    cal = calibration_set(stores.train, stats, stores.space, cfg)
    full = ShardSet(stores.train, stats, stores.space)
    n, W = len(cal), full.width
    assert W == 256 and n >= 2

    def views(seed):
        loader = calibration_loader(cal, 3, 0, seed)
        return [b["source"] for b in loader]

    batches = views(7)
    index = np.concatenate([b["index"].numpy() for b in batches])
    # ceil(256 / 100) = 3 crops of each scan, 100 columns wide, and no labels read
    assert sorted(index.tolist()) == sorted(list(range(n)) * 3)
    assert all(b["image"].shape[-1] == 100 and "semantic" not in b for b in batches)
    again = views(7)
    assert all(torch.equal(a["image"], b["image"]) for a, b in zip(batches, again, strict=True))
    other = views(8)
    assert not all(torch.equal(a["image"], b["image"]) for a, b in zip(batches, other, strict=True))
    # each view is a window of the scan, some of them mirrored
    images = np.concatenate([b["image"].numpy() for b in batches])
    mirrored = 0
    for k in range(len(index)):
        whole = full.load(int(index[k]))["image"][4]  # intensity: the same under a flip
        crop = images[k, 4]
        fits = [c0 for c0 in range(W - 100 + 1) if np.array_equal(whole[:, c0 : c0 + 100], crop)]
        flipped = whole[:, ::-1]
        back = [c0 for c0 in range(W - 100 + 1) if np.array_equal(flipped[:, c0 : c0 + 100], crop)]
        assert fits or back
        mirrored += bool(back) and not fits
    assert 0 < mirrored < len(index)
    # without crops (crop_width >= the width): one whole view of each scan
    whole_cfg = TrainConfig(crop_width=10_000)
    whole = calibration_set(stores.train, stats, stores.space, whole_cfg)
    sizes = [b["source"]["image"].shape for b in calibration_loader(whole, 4, 0, 0)]
    assert sum(s[0] for s in sizes) == n and all(s[-1] == W for s in sizes)


def test_a_store_held_in_memory_gives_the_scans_read_from_zarr(shards_dir, monkeypatch):
    import adaptlps.train.data as data_module

    stores = select_stores(TrainConfig(), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    items = {}
    for memory_mb in (0, 1024):
        monkeypatch.setattr(data_module, "MEMORY_STORE_MB", memory_mb)
        s = ShardSet(stores.train, stats, stores.space, crop_width=100)
        items[memory_mb] = [s.load(k, np.random.default_rng(k)) for k in range(len(s))]
        assert all(r.in_memory == (memory_mb > 0) for r in s._groups.values())
        # a scan read from the store is its own array (a view of the held store would let a
        # caller's change reach every later read; same dtype, so np.asarray would be a view)
        reader, i = s._locate(0)
        first = reader.scan("range_image", i, np.float32)
        first[:] = 7.0
        assert not (reader.scan("range_image", i, np.float32) == 7.0).all()
    for a, b in zip(items[0], items[1024], strict=True):
        assert a.keys() == b.keys()
        assert all(
            np.array_equal(a[k], b[k]) and np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
            for k in a
        )


def test_flip_mirrors_columns_and_negates_y(shards_dir):
    stores = select_stores(TrainConfig(), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    s = ShardSet(stores.train, stats, stores.space, crop_width=10_000, flip=True)
    plain = s.load(1)
    flipped = [s.load(1, np.random.default_rng(k)) for k in range(8)]
    mirrored = [f for f in flipped if not np.array_equal(f["semantic"], plain["semantic"])]
    assert mirrored, "no seed flipped"
    f = mirrored[0]
    assert np.array_equal(f["semantic"], plain["semantic"][:, ::-1])
    y_plain = plain["image"][2] * stats.std[2] + stats.mean[2]
    y_flip = f["image"][2] * stats.std[2] + stats.mean[2]
    valid = plain["mask"][:, ::-1]
    assert np.allclose(y_flip[valid], -y_plain[:, ::-1][valid], atol=1e-4)


def test_intensity_dropout_blanks_the_channel_of_some_training_scans_only(shards_dir):
    stores = select_stores(TrainConfig(), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    whole = dict(crop_width=10_000, flip=False)  # no crop or flip: no other draw
    plain = ShardSet(stores.train, stats, stores.space, **whole)
    always = ShardSet(stores.train, stats, stores.space, intensity_dropout=1.0, **whole)
    half = ShardSet(stores.train, stats, stores.space, intensity_dropout=0.5, **whole)
    a, b = plain.load(0, np.random.default_rng(0)), always.load(0, np.random.default_rng(0))
    assert np.abs(a["image"][4]).max() > 0 and (b["image"][4] == 0).all()
    assert np.array_equal(a["image"][:4], b["image"][:4])  # geometry untouched
    assert np.array_equal(a["center"], b["center"]) and np.array_equal(a["semantic"], b["semantic"])
    # At 0 no draw is taken (a run without it draws exactly as before); evaluation never drops.
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    plain.load(0, rng)
    assert rng.bit_generator.state == state
    assert np.array_equal(always.load(0)["image"], plain.load(0)["image"])
    dropped = [(half.load(0, np.random.default_rng(k))["image"][4] == 0).all() for k in range(16)]
    assert 0 < sum(dropped) < 16
    with pytest.raises(ConfigError, match="intensity_dropout"):
        TrainConfig(intensity_dropout=1.5)


def test_sampler_is_deterministic_resumable_and_disjoint_across_ranks():
    def keys(**kw):
        args = dict(n_train=10, n_target=7, seed=3, batch_size=2, steps_per_epoch=5, total_steps=12)
        args.update(kw)
        return list(RunSampler(**args))

    full = keys()
    assert full == keys() and len(full) == 24
    assert keys(start_step=7) == full[14:]  # resuming at step 7 reads what step 7.. would have
    epoch0 = [k[0] for k in full[:10]]
    assert sorted(epoch0) == list(range(10))  # one epoch is a permutation of the scans
    assert [k[0] for k in full[10:20]] != epoch0  # reshuffled per epoch
    assert sorted(k[1] for k in full[:7]) == list(range(7))  # target cycles on its own
    r0 = keys(world=2, rank=0, steps_per_epoch=2, total_steps=2)
    r1 = keys(world=2, rank=1, steps_per_epoch=2, total_steps=2)
    assert not {k[0] for k in r0} & {k[0] for k in r1}
    assert len({k[3] for k in r0 + r1}) == 8  # distinct sample positions, so distinct augmentations
    # One target scan a step: the first slot takes it, the target scans still in their order.
    one = keys(target_batch_size=1)
    assert [k[1] for k in one[1::2]] == [-1] * 12
    assert [k[1] for k in one[::2]] == [k[1] for k in full[:12]]
    assert [k[:1] + k[2:] for k in one] == [k[:1] + k[2:] for k in full]  # the source as before
    assert keys(target_batch_size=2) == full


def test_paired_items_and_collate(shards_dir):
    stores = select_stores(TrainConfig(method="adaptlps"), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    ds = PairedDataset(
        ShardSet(stores.train, stats, stores.space, crop_width=64),
        ShardSet(stores.target_train, stats, stores.space, crop_width=64),
    )
    batch = collate([ds[(0, 1, 5, 0)], ds[(2, 3, 5, 1)]])
    assert set(batch) == {"source", "target"}
    src = batch["source"]
    assert src["image"].shape == (2, 5, 32, 64) and src["center"].shape == (2, 1, 32, 64)
    assert (
        src["offset"].shape == (2, 3, 32, 64) and src["semantic"].dtype.is_floating_point is False
    )
    fewer = collate([ds[(0, 1, 5, 0)], ds[(2, -1, 5, 1)]])  # one target scan for two source
    assert fewer["source"]["image"].shape[0] == 2 and fewer["target"]["image"].shape[0] == 1
    again = collate([ds[(0, 1, 5, 0)], ds[(2, 3, 5, 1)]])
    assert (again["target"]["image"] == batch["target"]["image"]).all()  # keys fix the augmentation
    # the target's intensity channel is shifted against the source (different calibration)
    assert batch["target"]["image"][:, 4].mean() < batch["source"]["image"][:, 4].mean()


@pytest.mark.parametrize("memory_mb", [0, 1024])  # scan by scan from zarr; whole stores in memory
def test_an_adapting_run_never_reads_the_target_labels(shards_dir, monkeypatch, memory_mb):
    import adaptlps.train.data as data_module

    monkeypatch.setattr(data_module, "MEMORY_STORE_MB", memory_mb)
    cfg = TrainConfig(method="adaptlps", crop_width=64)
    stores = select_stores(cfg, shards_dir)
    stats = compute_stats(stores.train, stores.space)
    target = target_training_set(stores.target_train, stats, stores.space, cfg)
    labelled = ShardSet(stores.target_train, stats, stores.space, crop_width=64)
    read, real_group = [], data_module._group

    class Array:  # an array of a store that records each read of its values
        def __init__(self, array, name):
            self.array, self.name, self.nbytes = array, name, array.nbytes

        def __getitem__(self, index):
            read.append(self.name)
            return self.array[index]

    class Recording:  # a store's group whose arrays record their reads
        def __init__(self, path):
            self.group = real_group(path)

        def __contains__(self, name):
            return name in self.group

        def __getitem__(self, name):
            return Array(self.group[name], name)

    monkeypatch.setattr(data_module, "_group", Recording)
    batch = collate([PairedDataset(labelled, target)[(0, 1, 5, 0)]])["target"]
    assert set(batch) == {"image", "xyz", "mask", "index"}
    assert read.count("semantic") == 1 and read.count("instance") == 1  # the source side's only
    # the same crop and flip as a labelled read of the scan
    rng = np.random.default_rng(5)
    same = labelled.load(1, np.random.default_rng(5))
    assert (target.load(1, rng)["image"] == same["image"]).all()


def test_per_point_arrays_for_evaluation(shards_dir):
    stores = select_stores(TrainConfig(), shards_dir)
    stats = compute_stats(stores.train, stores.space)
    ev = ShardSet(stores.target_val, stats, stores.space, with_points=True)
    item = ev.load(0)
    assert (
        item["point_row"].shape == item["point_semantic"].shape
        and (item["point_row"] == -1).sum() == 5
    )
    # a store without per-point arrays falls back to pixels
    assert not ShardSet(stores.source_val, stats, stores.space, with_points=True).with_points


def test_metric_instance_targets_point_to_the_mean_point():
    sem = np.zeros((6, 8), np.int64)
    inst = np.zeros((6, 8), np.int64)
    sem[1:4, 2:5], inst[1:4, 2:5] = CAR, 7
    mask = np.ones((6, 8), bool)
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(3, 6, 8)).astype(np.float32)
    xyz[:, 1:4, 2:5] += np.array([10.0, -3.0, 0.5], np.float32)[:, None, None]
    center, offset = instance_targets(sem, inst, mask, CHALLENGE16.thing_mask(), 1.0, xyz)
    assert offset.shape == (3, 6, 8)
    car = sem == CAR
    mean = xyz[:, car].mean(1)
    # every car pixel's point plus its offset is the car's mean point; elsewhere 0
    # (offsets are in each pixel's radial/tangential/up frame)
    world = from_local(offset[:, car], xyz[:, car])
    np.testing.assert_allclose((xyz[:, car] + world), mean[:, None].repeat(9, 1), atol=1e-5)
    assert (offset[:, ~car] == 0).all()
    # the peak is the car pixel whose point lies nearest the mean point
    nearest = np.argmin(((xyz[:, car] - mean[:, None]) ** 2).sum(0))
    rows, cols = np.nonzero(car)
    assert center[0, rows[nearest], cols[nearest]] == pytest.approx(1.0)
    assert center.argmax() == rows[nearest] * 8 + cols[nearest]


def test_a_damaged_chunk_is_one_line_naming_the_store(tmp_path, write_store):
    path = write_store(tmp_path / "virtual_train.zarr", "virtual", "train", 3, seed=1)
    chunks = sorted(
        p for p in (path / "range_image").rglob("*") if p.is_file() and p.name != "zarr.json"
    )
    assert chunks
    for chunk in chunks:
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2 :] = b"\x00garbage" * (len(data) // 16 + 1)
        chunk.write_bytes(bytes(data[: len(chunk.read_bytes())]))
    stores = select_stores(TrainConfig(), tmp_path)
    stats = DataStats(np.zeros(5, np.float32), np.ones(5, np.float32), np.ones(17, np.float32))
    with pytest.raises(DataError, match="range_image, scan 0: damaged chunk") as err:
        ShardSet(stores.train, stats, stores.space).load(0)
    assert "virtual_train.zarr" in str(err.value) and "\n" not in str(err.value)


def test_local_offsets_are_the_same_for_an_object_at_any_azimuth():
    # A car seen at another azimuth is the same pixels shifted by some columns in a range image:
    # its offsets must be the same numbers there too, or the convolutions cannot share them.
    sem = np.zeros((4, 16), np.int64)
    inst = np.zeros((4, 16), np.int64)
    sem[1:3, 2:6], inst[1:3, 2:6] = CAR, 1
    mask = np.ones((4, 16), bool)
    rows, cols = np.mgrid[0:4, 0:16]
    az = np.pi - 2 * np.pi * (cols + 0.5) / 16
    xyz = np.stack([10 * np.cos(az), 10 * np.sin(az), -0.1 * rows]).astype(np.float32)
    _, a = instance_targets(sem, inst, mask, CHALLENGE16.thing_mask(), 1.0, xyz)
    _, b = instance_targets(
        np.roll(sem, 7, 1), np.roll(inst, 7, 1), mask, CHALLENGE16.thing_mask(), 1.0, xyz
    )
    np.testing.assert_allclose(np.roll(a, 7, 2), b, atol=1e-5)
    assert np.abs(a).max() > 0.5
