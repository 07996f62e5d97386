import math
import warnings

import numpy as np
import ot
import pytest
import torch

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.train.ot import (
    fsot_cost,
    fsot_feature_cost,
    ms_fsot_loss,
    sinkhorn_unbalanced,
    squared_distances,
    stuff_thing_mask_plan,
)

INF = float("inf")
# Both solvers of the CPU: the fused one-pass sweep (the default there) and the torch one (the
# GPU's, run here on the CPU).
BACKENDS = ["fused", "torch"]
backends = pytest.mark.parametrize("backend", BACKENDS)


def random_problem(seed, n, m, d=6, spread=1.0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    y = rng.normal(size=(m, d)) + 0.5
    cost = ((x[:, None] - y[None]) ** 2).sum(-1)
    cost = spread * cost / cost.mean()
    a = rng.uniform(0.5, 1.5, n)
    b = rng.uniform(0.5, 1.5, m)
    return a / a.sum(), b / b.sum() * rng.uniform(0.7, 1.3), cost


def pot_plan(a, b, cost, reg, reg_m):
    # POT's converged plan of the same problem (reg_type="entropy"), in float64.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ot.unbalanced.sinkhorn_unbalanced(
            a, b, cost, reg, reg_m, reg_type="entropy", numItermax=200000, stopThr=1e-14
        )


def rel(p, ref):
    return float(np.abs(np.asarray(p, np.float64) - ref).max() / np.abs(ref).max())


CASES = [
    # seed, n, m, reg, reg_m
    (0, 30, 40, 0.1, 1.0),
    (1, 57, 41, 0.05, 0.5),
    (2, 80, 100, 0.02, 2.0),
    (3, 64, 64, 0.05, (1.0, INF)),  # semi-relaxed
    (4, 50, 50, 0.05, INF),  # balanced
    (5, 60, 45, 0.01, 1.0),
]


@pytest.mark.parametrize(("seed", "n", "m", "reg", "reg_m"), CASES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@backends
def test_plan_equals_pot(seed, n, m, reg, reg_m, dtype, backend):
    a, b, cost = random_problem(seed, n, m)
    if reg_m == INF:
        b = b / b.sum() * a.sum()  # balanced OT needs equal masses
    ref = pot_plan(a, b, cost, reg, reg_m)
    plan, info = sinkhorn_unbalanced(
        torch.tensor(a, dtype=dtype),
        torch.tensor(b, dtype=dtype),
        torch.tensor(cost, dtype=dtype),
        reg,
        reg_m,
        max_iter=20000,
        return_info=True,
        backend=backend,
    )
    assert info.converged
    assert plan.dtype == dtype
    assert rel(plan.numpy(), ref) < (1e-6 if dtype == torch.float64 else 1e-4)


def test_kl_reference_is_pots_kl_problem_and_not_the_default():
    # reg_type="kl" (POT's default) has the reference measure a b^T (Chizat et al.): our "kl"
    # is that plan, and our default ("entropy") a different one, which this keeps us from
    # matching by accident.
    a, b, cost = random_problem(7, 20, 30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kl = ot.unbalanced.sinkhorn_unbalanced(
            a, b, cost, 0.1, 1.0, reg_type="kl", numItermax=100000, stopThr=1e-14
        )
    a, b, cost = (torch.tensor(x) for x in (a, b, cost))
    assert rel(sinkhorn_unbalanced(a, b, cost, 0.1, 1.0, reg_type="kl").numpy(), kl) < 1e-6
    assert rel(sinkhorn_unbalanced(a, b, cost, 0.1, 1.0).numpy(), kl) > 1e-2


def test_kl_reference_destroys_mass_where_entropy_creates_it():
    # Uniform masses 1/n on costs near their mean (MS-FSOT divides by the mean): the all-ones
    # reference adds mass as n grows; KL(P | a b^T) keeps the plan below the marginals' mass.
    g = torch.Generator().manual_seed(0)
    masses = {}
    for n in (256, 1024):
        cost = torch.rand(n, n, generator=g, dtype=torch.float64) * 2
        a = torch.full((n,), 1.0 / n, dtype=torch.float64)
        for kind in ("entropy", "kl"):
            plan = sinkhorn_unbalanced(a, a, cost, 0.1, 1.0, reg_type=kind)
            masses[kind, n] = plan.sum().item()
    assert masses["entropy", 1024] > masses["entropy", 256] > 1.0
    assert masses["kl", 256] < 1.0 and masses["kl", 1024] < 1.0
    with pytest.raises(ValueError, match="reg_type"):
        sinkhorn_unbalanced(a, a, cost, 0.1, 1.0, reg_type="l2")


@backends
def test_batched_and_padded_equal_single_problems(backend):
    problems = [random_problem(10 + k, n, m) for k, (n, m) in enumerate([(20, 30), (35, 12)])]
    n_max, m_max = 35, 30
    a = torch.zeros(2, n_max, dtype=torch.float64)
    b = torch.zeros(2, m_max, dtype=torch.float64)
    cost = torch.full((2, n_max, m_max), 5.0, dtype=torch.float64)
    for k, (pa, pb, pc) in enumerate(problems):
        n, m = pc.shape
        a[k, :n], b[k, :m], cost[k, :n, :m] = torch.tensor(pa), torch.tensor(pb), torch.tensor(pc)
    plans = sinkhorn_unbalanced(a, b, cost, 0.05, 1.0, backend=backend)
    for k, (pa, pb, pc) in enumerate(problems):
        n, m = pc.shape
        single = sinkhorn_unbalanced(
            torch.tensor(pa), torch.tensor(pb), torch.tensor(pc), 0.05, 1.0, backend=backend
        )
        assert torch.allclose(plans[k, :n, :m], single, rtol=1e-6, atol=1e-12)
        assert plans[k, n:].abs().sum() == 0 and plans[k, :, m:].abs().sum() == 0


@backends
def test_float32_small_reg_where_pot_returns_an_empty_plan(backend):
    a, b, cost = random_problem(3, 40, 50, spread=2.0)
    reg = 0.004  # exp(-cost / reg) underflows in float32 for every entry
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pot32 = ot.unbalanced.sinkhorn_unbalanced(
            a.astype(np.float32),
            b.astype(np.float32),
            cost.astype(np.float32),
            reg,
            1.0,
            reg_type="entropy",
        )
    ref = pot_plan(a, b, cost, reg, 1.0)
    # The failure this solver must not have: POT's float32 plan is empty (mass ~1e-15).
    assert float(pot32.sum()) < 1e-9 * float(ref.sum())
    plan, info = sinkhorn_unbalanced(
        torch.tensor(a, dtype=torch.float32),
        torch.tensor(b, dtype=torch.float32),
        torch.tensor(cost, dtype=torch.float32),
        reg,
        1.0,
        max_iter=20000,
        return_info=True,
        backend=backend,
    )
    assert info.converged
    assert info.absorptions > 1  # the potentials travel far from their start
    assert rel(plan.numpy(), ref) < 1e-4


@backends
def test_unconverged_warns_or_raises_and_plan_stays_valid(backend):
    a, b, cost = random_problem(4, 30, 30)
    args = (torch.tensor(a), torch.tensor(b), torch.tensor(cost), 0.01, 1.0)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        plan = sinkhorn_unbalanced(*args, max_iter=2, backend=backend)
    assert torch.isfinite(plan).all() and (plan >= 0).all() and plan.sum() > 0
    with pytest.raises(AdaptLPSError, match="did not converge"):
        sinkhorn_unbalanced(*args, max_iter=2, on_fail="raise", backend=backend)


def test_bad_arguments():
    a, b, cost = (torch.tensor(x) for x in random_problem(0, 5, 6))
    with pytest.raises(ValueError):
        sinkhorn_unbalanced(a, b, cost, 0.0, 1.0)
    with pytest.raises(ValueError):
        sinkhorn_unbalanced(a, b, cost.T, 0.1, 1.0)
    with pytest.raises(ValueError, match="equal masses"):
        sinkhorn_unbalanced(a, 2 * b, cost, 0.1, INF)
    with pytest.raises(ValueError, match="positive mass"):
        sinkhorn_unbalanced(a, 0 * b, cost, 0.1, 1.0)
    with pytest.raises(AdaptLPSError, match="non-finite"):
        sinkhorn_unbalanced(a, b, cost.clone().fill_(math.nan), 0.1, 1.0)
    with pytest.raises(ValueError, match="backend"):
        sinkhorn_unbalanced(a, b, cost, 0.1, 1.0, backend="numpy")


def test_no_gradient_through_the_solver():
    a, b, cost = (torch.tensor(x) for x in random_problem(0, 8, 9))
    cost.requires_grad_(True)
    plan = sinkhorn_unbalanced(a, b, cost, 0.1, 1.0)
    assert not plan.requires_grad


@backends
def test_fixed_omega_without_translation_reaches_the_same_plan(backend):
    a, b, cost = random_problem(2, 40, 45)
    ref = pot_plan(a, b, cost, 0.05, 1.0)
    for kwargs in ({"omega": 1.0, "translate": False}, {"omega": 1.5}, {"translate": False}):
        plan = sinkhorn_unbalanced(
            torch.tensor(a),
            torch.tensor(b),
            torch.tensor(cost),
            0.05,
            1.0,
            max_iter=20000,
            backend=backend,
            **kwargs,
        )
        assert rel(plan.numpy(), ref) < 1e-6, kwargs


def test_squared_distances_and_cost_scale():
    x = torch.randn(7, 5, dtype=torch.float64)
    y = torch.randn(9, 5, dtype=torch.float64)
    assert torch.allclose(squared_distances(x, y), torch.cdist(x, y) ** 2, atol=1e-10)
    # Per-channel means: doubling the channels by repetition leaves the cost unchanged.
    c1 = fsot_cost(x, y, x[:, :2], y[:, :2])
    c2 = fsot_cost(x.repeat(1, 2), y.repeat(1, 2), x[:, :2].repeat(1, 3), y[:, :2].repeat(1, 3))
    assert torch.allclose(c1, c2, atol=1e-10)


def _features(seed, n=96, d=16):
    # Samples of one fixed 4-cluster distribution (the centres do not depend on the seed).
    centers = torch.randn(4, d, generator=torch.Generator().manual_seed(1234))
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 4, (n,), generator=g)
    return centers[labels] + 0.2 * torch.randn(n, d, generator=g)


def test_ot_loss_falls_as_target_moves_towards_source():
    src = _features(0)
    tgt0 = _features(1)
    shift = torch.linspace(-1.0, 1.0, 16)
    values = []
    for t in (1.0, 0.6, 0.3, 0.1, 0.0):
        tgt = tgt0 + t * 3.0 * shift  # a domain shift that shrinks to nothing
        result = ms_fsot_loss([fsot_cost(src, tgt)], reg=0.1, reg_m=1.0)
        values.append(float(result.loss))
    assert all(v1 > v2 for v1, v2 in zip(values, values[1:], strict=False)), values


def test_ot_loss_gradient_moves_target_towards_source():
    src = _features(0)
    tgt = (_features(1) + 1.5).requires_grad_(True)
    opt = torch.optim.SGD([tgt], lr=200.0)
    first = None
    for _ in range(20):
        result = ms_fsot_loss([fsot_cost(src, tgt)], reg=0.1, reg_m=1.0)
        first = float(result.loss.detach()) if first is None else first
        opt.zero_grad()
        result.loss.backward()
        opt.step()
    assert float(result.loss.detach()) < 0.5 * first
    before = (_features(1) + 1.5).mean(0) - src.mean(0)
    assert (tgt.detach().mean(0) - src.mean(0)).norm() < 0.5 * before.norm()


def test_multi_scale_weights_and_empty_scale():
    src, tgt = _features(0), _features(1) + 0.5
    c = fsot_cost(src, tgt)
    one = ms_fsot_loss([c], 0.1, 1.0)
    multi = ms_fsot_loss([c, c[:0], c[:50, :70]], 0.1, 1.0, weights=[2.0, 5.0, 0.5])
    assert multi.per_scale[1] == 0
    assert torch.isclose(multi.per_scale[0], one.per_scale[0], rtol=1e-4)
    expected = 2.0 * multi.per_scale[0] + 0.5 * multi.per_scale[2]
    assert torch.isclose(multi.loss, expected, rtol=1e-5)


def test_stuff_thing_mask_zeroes_and_renormalises():
    g = torch.Generator().manual_seed(0)
    plan = torch.rand(6, 5, generator=g)
    src_thing = torch.tensor([True, True, False, False, False, True])
    tgt_thing = torch.tensor([False, True, True, False, False])
    masked = stuff_thing_mask_plan(plan, src_thing, tgt_thing)
    forbidden = src_thing[:, None] != tgt_thing[None, :]
    assert masked[forbidden].abs().max() == 0
    assert torch.isclose(masked.sum(), plan.sum())
    ratio = masked[~forbidden] / plan[~forbidden]
    assert torch.allclose(ratio, ratio[0].expand_as(ratio))

    src, tgt = _features(0, n=8), _features(1, n=5)
    result = ms_fsot_loss(
        [fsot_cost(src, tgt)], 0.1, 1.0, src_thing=[src_thing.repeat(2)[:8]], tgt_thing=[tgt_thing]
    )
    assert torch.isfinite(result.loss)


@pytest.mark.gpu
def test_cuda_float32_matches_cpu():
    a, b, cost = random_problem(5, 300, 200)
    args = (0.02, 1.0)
    cpu = sinkhorn_unbalanced(torch.tensor(a), torch.tensor(b), torch.tensor(cost), *args)
    gpu = sinkhorn_unbalanced(
        *(torch.tensor(x, dtype=torch.float32, device="cuda") for x in (a, b, cost)), *args
    )
    assert rel(gpu.double().cpu().numpy(), cpu.numpy()) < 1e-4


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_float32_breakdown_is_solved_again_in_float64(monkeypatch, backend):
    import adaptlps.train.ot as ot_module

    a, b, cost = random_problem(3, 40, 30)
    a, b, cost = (torch.tensor(x, dtype=torch.float32) for x in (a, b, cost))
    name = {"fused": "_solve_fused", "torch": "_solve"}[backend]
    real = getattr(ot_module, name)
    dtypes = []

    def flaky(a_, b_, cost_, *args):
        dtypes.append(cost_.dtype)
        plan, info, finite = real(a_, b_, cost_, *args)
        if cost_.dtype == torch.float32:  # as the float32 breakdown seen in a benchmark run
            plan = plan.clone()
            plan[0, 0, 0] = math.nan
            finite = False
        return plan, info, finite

    monkeypatch.setattr(ot_module, name, flaky)
    plan, info = sinkhorn_unbalanced(
        a, b, cost, 0.1, 1.0, tol=1e-6, return_info=True, backend=backend
    )
    assert dtypes == [torch.float32, torch.float64] and info.float64_retry
    assert plan.dtype == torch.float32 and bool(torch.isfinite(plan).all())
    ref = pot_plan(a.double().numpy(), b.double().numpy(), cost.double().numpy(), 0.1, 1.0)
    assert rel(plan.double().numpy(), ref) < 1e-4
    monkeypatch.setattr(ot_module, name, real)
    info = sinkhorn_unbalanced(a, b, cost, 0.1, 1.0, return_info=True, backend=backend)[1]
    assert not info.float64_retry


def test_fused_rows_split_between_threads_give_the_torch_plan():
    # Large enough for the sweep to split its rows between two threads (ot_cpu.row_chunks).
    from adaptlps.train import ot_cpu

    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(2, 1100, 16, generator=g), torch.randn(2, 1000, 16, generator=g) + 0.3
    cost = torch.cdist(x, y) ** 2
    cost = cost / cost.mean()
    a, b = torch.full((2, 1100), 1 / 1100), torch.full((2, 1000), 1 / 1000)
    a[1, 1050:] = 0.0  # padding in one problem
    assert len(ot_cpu.row_chunks(cost.numpy(), 2)) == 2
    plans, infos = {}, {}
    for backend in BACKENDS:
        plans[backend], infos[backend] = sinkhorn_unbalanced(
            a, b, cost, 0.05, 1.0, threads=2, backend=backend, return_info=True
        )
        assert infos[backend].converged
    assert rel(plans["fused"].double().numpy(), plans["torch"].double().numpy()) < 1e-4
    assert plans["fused"][1, 1050:].abs().sum() == 0
    assert torch.allclose(infos["fused"].log_u, infos["torch"].log_u, atol=1e-3)


@pytest.mark.parametrize("reg", [0.05, 0.004])
def test_the_compiled_serial_loop_takes_the_threaded_loops_steps(monkeypatch, reg):
    # One thread runs the iterations in one compiled call (ot_cpu.solve_serial), threads in a
    # Python loop over the threaded kernels: the same steps, absorptions (reg 0.004: the
    # kernel underflows) and relaxation factor included. Two threads add the column sums in
    # another order, so float32 rounding may move the stopping point by an iteration or so.
    from adaptlps.train import ot_cpu

    problems = [random_problem(seed, 40, 50, spread=2.0) for seed in (2, 3)]
    a, b, cost = (
        torch.tensor(np.stack(x), dtype=torch.float32) for x in zip(*problems, strict=True)
    )
    b[1, 45:] = 0.0  # padding in one problem
    runs = {}
    for threads, entries in ((1, ot_cpu.PARALLEL_ENTRIES), (2, 0)):
        monkeypatch.setattr(ot_cpu, "PARALLEL_ENTRIES", entries)
        assert len(ot_cpu.row_chunks(cost.numpy(), threads)) == threads
        runs[threads] = sinkhorn_unbalanced(
            a, b, cost, reg, 1.0, max_iter=20000, threads=threads, return_info=True
        )
    (serial, s_info), (threaded, t_info) = runs[1], runs[2]
    assert s_info.converged and t_info.converged
    assert s_info.absorptions == t_info.absorptions
    assert abs(s_info.iterations - t_info.iterations) <= max(1, s_info.iterations // 100)
    assert s_info.omega == pytest.approx(t_info.omega, rel=1e-4)
    assert s_info.omega > 1.0 and (s_info.absorptions > 1) == (reg < 0.01)
    assert torch.allclose(serial, threaded, rtol=1e-4, atol=1e-9)
    assert torch.equal(s_info.error > 0, t_info.error > 0)


def test_feature_cost_gives_the_loss_and_gradient_of_the_explicit_cost():
    # Two scales, one with the stuff/thing mask: the closed form of sum(P * C) in the features
    # must equal autograd through the explicit cost matrix, value and gradient.
    g = torch.Generator().manual_seed(5)
    shapes = [(40, 30, 8, 4), (25, 33, 16, 4)]
    feats = [
        [
            torch.randn(k, c, generator=g, requires_grad=True)
            for k, c in ((n, d), (m, d), (n, e), (m, e))
        ]
        for n, m, d, e in shapes
    ]
    things = [
        (torch.rand(n, generator=g) < 0.3, torch.rand(m, generator=g) < 0.3)
        for n, m, _, _ in shapes
    ]
    results, grads = [], []
    for make in (fsot_cost, fsot_feature_cost):
        costs = [make(*f) for f in feats]
        r = ms_fsot_loss(
            costs, 0.1, 1.0, weights=[1.0, 0.5], src_thing=[t[0] for t in things],
            tgt_thing=[t[1] for t in things],
        )  # fmt: skip
        (grad,) = [torch.autograd.grad(r.loss, [x for f in feats for x in f])]
        results.append(r)
        grads.append(grad)
    explicit, closed = results
    assert torch.allclose(explicit.loss, closed.loss, rtol=1e-5)
    assert torch.allclose(explicit.per_scale, closed.per_scale, rtol=1e-5)
    assert torch.allclose(explicit.mass, closed.mass)
    for ge, gc in zip(*grads, strict=True):
        assert ge.abs().max() > 0
        assert torch.allclose(ge, gc, rtol=1e-4, atol=1e-6)
    assert fsot_feature_cost(*feats[0]).shape == (40, 30)
    assert torch.allclose(fsot_feature_cost(*feats[0]).matrix(), fsot_cost(*feats[0]).detach())


@backends
@pytest.mark.parametrize("value", [math.nan, INF, -INF])
def test_a_non_finite_cost_entry_anywhere_is_refused(backend, value):
    # Also in a padded row and in the second thread's rows: the fused solver checks the cost in
    # the same pass that gives its c-transforms.
    a, b, cost = (torch.tensor(x, dtype=torch.float32) for x in random_problem(4, 1100, 1000))
    a, b, cost = a.repeat(2, 1), b.repeat(2, 1), cost.repeat(2, 1, 1)
    a[1, 5] = 0.0
    for where in [(0, 3, 7), (1, 5, 2), (1, 1099, 999)]:
        bad = cost.clone()
        bad[where] = value
        with pytest.raises(AdaptLPSError, match="non-finite"):
            sinkhorn_unbalanced(a, b, bad, 0.1, 1.0, threads=2, backend=backend)


def test_the_plan_pass_reports_a_non_finite_plan():
    from adaptlps.train import ot_cpu

    kernel = np.ones((1, 4, 5), np.float32)
    zeros_u, zeros_v = np.zeros((1, 4), np.float32), np.zeros((1, 5), np.float32)
    assert ot_cpu.scale_plan(kernel.copy(), zeros_u, zeros_v, 0, 4)
    kernel[0, 2, 3] = math.inf
    assert not ot_cpu.scale_plan(kernel.copy(), zeros_u, zeros_v, 0, 4)
    # exp(100) overflows float32: the scaled plan is not finite though the kernel is.
    assert not ot_cpu.scale_plan(np.ones((1, 4, 5), np.float32), zeros_u + 100.0, zeros_v, 0, 4)


@pytest.mark.parametrize("m", [1, 7, 16, 33, 100])
@pytest.mark.parametrize("padded", [False, True])
def test_the_c_transforms_are_the_row_and_column_minima(m, padded):
    from adaptlps.train import ot_cpu

    rng = np.random.default_rng(m)
    S, n = 2, 9
    C = rng.normal(size=(S, n, m)).astype(np.float32)
    row_ok = rng.random((S, n)) > 0.3 if padded else np.ones((S, n), bool)
    col_ok = rng.random((S, m)) > 0.3 if padded else np.ones((S, m), bool)
    col_ok[:, 0] = True  # every problem keeps a real column
    f, g = np.zeros((S, n), np.float32), np.full((S, m), np.inf, np.float32)
    assert ot_cpu.c_transforms(C, row_ok, col_ok, padded, f, g, 0, n)
    big = np.finfo(np.float32).max
    f_ref = np.where(row_ok, np.where(col_ok[:, None, :], C, big).min(2), 0.0)
    g_ref = np.where(row_ok[:, :, None], C - f_ref[:, :, None], np.inf).min(1)
    assert np.array_equal(f, f_ref) and np.array_equal(g, g_ref)
    # Rows in two chunks (as two threads take them), the first ending inside a block of rows.
    f2, g_a, g_b = np.zeros_like(f), np.full_like(g, np.inf), np.full_like(g, np.inf)
    assert ot_cpu.c_transforms(C, row_ok, col_ok, padded, f2, g_a, 0, 5)
    assert ot_cpu.c_transforms(C, row_ok, col_ok, padded, f2, g_b, 5, n)
    assert np.array_equal(f2, f_ref) and np.array_equal(np.minimum(g_a, g_b), g_ref)


def test_the_compiled_kernel_build_is_exp_within_2_ulp_and_zero_on_padding():
    from adaptlps.train import ot_cpu

    rng = np.random.default_rng(0)
    S, n, m = 2, 6, 4099  # m not a multiple of any vector width
    C = rng.uniform(-88.7, 85.0, (S, n, m)).astype(np.float32)
    C[0, 0, :2] = [200.0, -500.0]  # far below exp's range (-> 0) and above it (-> inf)
    f = rng.uniform(-1, 1, (S, n)).astype(np.float32)
    g = rng.uniform(-1, 1, (S, m)).astype(np.float32)
    ok_r, ok_c = np.ones((S, n), bool), np.ones((S, m), bool)
    K = np.full_like(C, np.nan)
    ot_cpu.build_kernel(K, C, f, g, np.float32(1.0), ok_r, ok_c, False, 0, n)
    x = (f[:, :, None] + g[:, None, :] - C).astype(np.float32)
    ref = np.exp(x.astype(np.float64))
    normal = (x > -86.0) & (ref < np.finfo(np.float32).max)
    ulps = np.abs(K[normal] - ref[normal]) / np.spacing(ref[normal].astype(np.float32))
    assert ulps.max() <= 2.0
    assert (K[x <= -86.0] == 0).all() and np.isinf(K[x > 88.8]).all()
    assert K[0, 0, 0] == 0 and np.isinf(K[0, 0, 1])

    row_ok, col_ok = ok_r.copy(), ok_c.copy()
    row_ok[1, 2], col_ok[0, 5] = False, False
    P = np.full_like(C, np.nan)
    ot_cpu.parallel_build_kernel([(0, 3), (3, n)], C, f, g, 1.0, row_ok, col_ok, True, P)
    mask = row_ok[:, :, None] & col_ok[:, None, :]
    assert (P[~mask] == 0).all() and np.array_equal(P[mask], K[mask])


@pytest.mark.parametrize("strict", [False, True])
def test_the_blocked_sweep_is_the_row_by_row_update(strict):
    # Rows go in blocks of ot_cpu._BLOCK; a padded row inside a block and a last partial block.
    from adaptlps.train import ot_cpu

    rng = np.random.default_rng(1)
    S, n, m = 2, 4 * ot_cpu._BLOCK + 3, 37
    K = rng.uniform(0.01, 1.0, (S, n, m))
    row_ok = np.ones((S, n), bool)
    row_ok[0, 5], row_ok[1, n - 1] = False, False
    K[~row_ok] = 0.0
    lu0, lv, f = (0.1 * rng.normal(size=(S, k)) for k in (n, m, n))
    a = rng.uniform(0.5, 1.5, (S, n)) / n
    log_a, floor_a = np.log(a), np.full(S, 1e-12)
    reg, inv1, fi1, damp1, w = 0.05, 1.0, 1.0 / 1.05, 1.0 / 1.05, 1.3

    lu, ktu, row_err = lu0.copy(), np.empty((S, m)), np.empty(S)
    assert ot_cpu.sweep(K, lu, lv, f, log_a, a, row_ok, floor_a, reg, inv1, fi1, damp1, w,
                        strict, 0, n, ktu, row_err)  # fmt: skip

    kv = np.einsum("snm,sm->sn", K, np.exp(lv))
    target = a * np.exp(-(f + reg * lu0) * inv1)
    err_ref = np.where(row_ok, np.abs(np.exp(lu0) * kv - target) / target, 0.0).max(1)
    new = fi1 * (log_a - np.log(np.where(row_ok, kv, 1.0))) - damp1 * f
    lu_ref = np.where(row_ok, w * new + (1 - w) * lu0, lu0)
    ktu_ref = np.einsum("snm,sn->sm", K, np.where(row_ok, np.exp(lu_ref), 0.0))
    assert np.allclose(lu, lu_ref, rtol=1e-12, atol=1e-12)
    assert np.allclose(ktu, ktu_ref, rtol=1e-12) and np.allclose(row_err, err_ref, rtol=1e-9)
