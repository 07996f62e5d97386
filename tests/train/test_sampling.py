import torch

from adaptlps.shared.labels import CHALLENGE16
from adaptlps.train.sampling import (
    curriculum_sample,
    downsample_labels,
    downsample_valid,
    ias_sample,
    random_sample,
)

THINGS = CHALLENGE16.things
CAR = CHALLENGE16.index("car")
PED = CHALLENGE16.index("pedestrian")
ROAD = CHALLENGE16.index("driveable_surface")
MANMADE = CHALLENGE16.index("manmade")


def scene():
    """Two (8, 64) label maps: road and manmade, cars and a pedestrian of very different sizes,
    ignore and invalid cells; instance ids repeat across images and appear on stuff too."""
    sem = torch.full((2, 8, 64), ROAD)
    inst = torch.zeros((2, 8, 64), dtype=torch.long)
    sem[:, :3] = MANMADE
    inst[:, :3, :10] = 7  # a stuff "instance" id: must not split manmade into two pairs
    sem[0, 3:8, 0:20], inst[0, 3:8, 0:20] = CAR, 1  # 100 cells
    sem[0, 3:5, 30:35], inst[0, 3:5, 30:35] = CAR, 2  # 10 cells
    sem[0, 6, 50:53], inst[0, 6, 50:53] = PED, 3  # 3 cells
    sem[1, 4:6, 10:40], inst[1, 4:6, 10:40] = CAR, 1  # 60 cells, same id as image 0's car
    sem[:, 7, 60:] = 0  # ignore
    valid = torch.ones((2, 8, 64), dtype=torch.bool)
    valid[:, 0, :] = False
    return sem, inst, valid


def pair_keys(sem, inst, valid, semantic_only=False):
    """{(image, class, instance): set of flat cells} of the usable cells."""
    thing = torch.zeros(CHALLENGE16.num_classes, dtype=torch.bool)
    thing[list(THINGS)] = True
    pairs = {}
    B, h, w = sem.shape
    for b in range(B):
        for r in range(h):
            for c in range(w):
                s = int(sem[b, r, c])
                if not valid[b, r, c] or s == 0:
                    continue
                i = int(inst[b, r, c]) if thing[s] and not semantic_only else 0
                pairs.setdefault((b, s, i), set()).add((b * h + r) * w + c)
    return pairs


def test_ias_draws_n_per_pair_within_each_pair():
    sem, inst, valid = scene()
    samples = ias_sample(sem, inst, valid, THINGS, 64, generator=torch.Generator().manual_seed(0))
    pairs = pair_keys(sem, inst, valid)
    assert len(pairs) == 8  # manmade, road, 3 things in image 0; manmade, road, 1 car in image 1
    assert samples.index.numel() == 64 * len(pairs)
    assert samples.by_ias.all()
    drawn = {}
    for cell, flag in zip(samples.index.tolist(), samples.is_thing.tolist(), strict=True):
        owner = [k for k, cells in pairs.items() if cell in cells]
        assert len(owner) == 1  # never an ignore or invalid cell
        drawn.setdefault(owner[0], []).append(cell)
        assert flag == (owner[0][1] in THINGS)
    for key, cells in pairs.items():
        got = drawn[key]
        assert len(got) == 64, key
        if len(cells) >= 64:
            assert len(set(got)) == 64, key  # without replacement
        else:
            assert set(got) == cells, key  # every cell of a small pair, then repeats


def test_ias_samples_are_random_but_reproducible():
    sem, inst, valid = scene()
    a = ias_sample(sem, inst, valid, THINGS, 16, generator=torch.Generator().manual_seed(1))
    b = ias_sample(sem, inst, valid, THINGS, 16, generator=torch.Generator().manual_seed(1))
    c = ias_sample(sem, inst, valid, THINGS, 16, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a.index, b.index)
    assert not torch.equal(a.index, c.index)


def test_semantic_only_samples_per_class():
    sem, inst, valid = scene()
    samples = ias_sample(sem, inst, valid, THINGS, 32, semantic_only=True)
    pairs = pair_keys(sem, inst, valid, semantic_only=True)
    assert len(pairs) == 7  # image 0: manmade, road, car, pedestrian; image 1: manmade, road, car
    assert samples.index.numel() == 32 * len(pairs)
    classes = sem.reshape(-1)[samples.index]
    image = samples.index // (8 * 64)
    for (b, s, _), _cells in pairs.items():
        assert int(((image == b) & (classes == s)).sum()) == 32


def test_max_samples_keeps_every_pair():
    sem, inst, valid = scene()
    samples = ias_sample(sem, inst, valid, THINGS, 64, max_samples=100)
    assert samples.index.numel() == 8 * (100 // 8)
    few = ias_sample(sem, inst, valid, THINGS, 64, max_samples=5)
    assert few.index.numel() == 5


def test_stuff_thing_flags_follow_the_class():
    sem, inst, valid = scene()
    samples = ias_sample(sem, inst, valid, THINGS, 8)
    classes = sem.reshape(-1)[samples.index]
    expected = torch.isin(classes, torch.tensor(THINGS))
    assert torch.equal(samples.is_thing, expected)
    assert samples.is_thing.any() and (~samples.is_thing).any()


def test_curriculum_fraction():
    sem, inst, valid = scene()
    total = 8 * 64
    for p in (0.0, 0.3, 1.0):
        samples = curriculum_sample(sem, inst, valid, THINGS, p, 64)
        assert samples.index.numel() == total
        assert int(samples.by_ias.sum()) == round(p * total)
        assert valid.reshape(-1)[samples.index].all()


def test_random_sampling():
    _, _, valid = scene()
    samples = random_sample(valid, 200, generator=torch.Generator().manual_seed(0))
    assert samples.index.numel() == 200 and not samples.by_ias.any()
    assert len(set(samples.index.tolist())) == 200  # without replacement while possible
    assert valid.reshape(-1)[samples.index].all()
    many = random_sample(valid[:, :2, :2], 10)
    assert many.index.numel() == 10  # with replacement: only 4 valid cells


def test_downsample_labels_majority():
    # (4, 8) -> (2, 4): 2 x 2 blocks.
    sem = torch.full((4, 8), ROAD)
    inst = torch.zeros((4, 8), dtype=torch.long)
    valid = torch.ones((4, 8), dtype=torch.bool)
    sem[0:2, 0:2], inst[0:2, 0:2] = CAR, 5  # block (0, 0): car 5 x3, road x1
    sem[1, 1], inst[1, 1] = ROAD, 0
    sem[0:2, 2:4] = 0  # block (0, 1): two ignore pixels, two road
    sem[1, 2:4] = ROAD
    valid[2:4, 0:2] = False  # block (1, 0): empty
    sem[2:4, 2:4], inst[2:4, 2:4] = CAR, torch.tensor([[1, 2], [2, 1]])  # block (1, 1): tie
    sem[2:4, 4:6] = CAR  # block (1, 2): car 9 on invalid pixels must not win
    inst[2:4, 4:6] = 9
    valid[2:4, 4:6] = torch.tensor([[False, False], [False, True]])
    sem[3, 5], inst[3, 5] = PED, 3
    s, i, v = downsample_labels(sem, inst, valid, (2, 4), THINGS)
    assert s.shape == (2, 4) and v.dtype == torch.bool
    assert (s[0, 0], i[0, 0]) == (CAR, 5)
    assert (s[0, 1], i[0, 1]) == (ROAD, 0)
    assert (s[1, 0], i[1, 0], v[1, 0]) == (0, 0, False)
    assert (s[1, 1], i[1, 1]) == (CAR, 1)  # ties: the smaller instance
    assert (s[1, 2], i[1, 2]) == (PED, 3)
    assert v.sum() == 7
    assert torch.equal(downsample_valid(valid, (2, 4)), v)


def test_downsample_labels_uneven_and_batched():
    sem = torch.full((3, 5, 13), MANMADE)
    inst = torch.randint(0, 4, (3, 5, 13))  # stuff instance ids are dropped with `things`
    valid = torch.ones((3, 5, 13), dtype=torch.bool)
    s, i, v = downsample_labels(sem, inst, valid, (2, 4), THINGS)
    assert s.shape == (3, 2, 4)
    assert (s == MANMADE).all() and (i == 0).all() and v.all()


def test_the_cpu_vote_gives_the_torch_vote():
    # The compiled per-cell vote of the CPU against the vectorised torch one (the GPU's), on
    # random labels with many ties, uneven cell sizes, invalid and ignored pixels.
    from adaptlps.train.sampling import _vote_cpu, _vote_torch

    g = torch.Generator().manual_seed(0)
    for shape, size in [((2, 32, 96), (8, 24)), ((3, 7, 45), (3, 11)), ((1, 32, 64), (32, 64))]:
        sem = torch.randint(0, 6, shape, generator=g)
        inst = torch.randint(0, 3, shape, generator=g) * 1000
        valid = torch.rand(shape, generator=g) > 0.2
        for things in (THINGS, None):
            cpu = _vote_cpu(sem, inst, valid, size, things)
            ref = _vote_torch(sem, inst, valid, size, things)
            for a, b in zip(cpu, ref, strict=True):
                assert a.dtype == b.dtype and torch.equal(a, b)
