"""Unbalanced optimal transport: the solver and the MS-FSOT loss.

The solver solves exactly POT's ``ot.unbalanced.sinkhorn_unbalanced(a, b, M, reg, reg_m,
reg_type="entropy")`` problem (Chizat et al. 2018, "Scaling algorithms for unbalanced optimal
transport problems")::

    min_P  <P, C> + reg * sum_ij (P_ij log P_ij - P_ij)
                  + reg_m1 * KL(P 1 | a) + reg_m2 * KL(P^T 1 | b),     P >= 0

with the generalised KL(x | y) = sum x log(x / y) - x + y. The reference measure of the entropy
term is the all-ones matrix (``reg_type="entropy"``; POT's default ``"kl"`` uses a b^T instead,
which is a different plan). Its first-order conditions are the fixed point POT iterates,
``u = (a / K v) ** (reg_m1 / (reg_m1 + reg))`` and the same for ``v``, with ``K = exp(-C / reg)``.
The problem is strictly convex, so the plan is unique and any convergent scheme reaches POT's plan.

How this one is fast and float32-safe:

* Log-domain potentials ``f = reg log u``, ``g = reg log v`` with Schmitzer's (2019) absorption: the
  iterations are matrix-vector products with a *stabilised* kernel
  ``K~ = exp((f + g - C) / reg)`` (whose entries are the current plan, so they neither overflow nor
  underflow where it matters) and the small scalings are absorbed into ``f``, ``g`` whenever they
  leave ``[exp(-tau), exp(tau)]``. Only absorptions pay an ``exp`` over the matrix.
* A translation step after every iteration (Sejourne et al. 2022, "translation invariant
  Sinkhorn"): shifting ``f + t, g - t`` leaves the plan unchanged but not the marginal penalties,
  and the best ``t`` has a closed form. This is an exact block-coordinate ascent step on the same
  concave dual, so the fixed point is unchanged, but it removes the slow "mass" mode that makes
  plain unbalanced Sinkhorn converge at rate ``reg_m / (reg_m + reg)``.
* Over-relaxation (Thibault et al. 2017) with the factor tuned online from the observed rate
  (Young's SOR formula), with a fallback to plain steps: 3-10x fewer iterations at small reg.
* Convergence is measured on the marginals: the stationarity conditions of the problem are
  ``P 1 = a exp(-f / reg_m1)`` and ``P^T 1 = b exp(-g / reg_m2)``; the solver stops when both hold
  to ``tol`` relative to the target, in every row and column (an L1 measure lets the plan's
  largest entries be 10-100x less accurate than the measure says). The row marginal of the state
  comes for free from the next iteration's product: checking costs no extra pass over the matrix.
* Batched over a leading dimension (e.g. the OT scales), so one loop serves all scales.
* On the CPU each iteration is one compiled sweep over the matrix (``ot_cpu.py``): row i's dot
  product gives the new u_i, and the same row, still in cache, is added into the column sums. On
  one thread the whole loop is one compiled call (no Python between two sweeps); with the rows
  split between threads, a Python loop calls the threaded kernels. On
  other devices the same iteration is two torch matrix-vector products. Outside the loop the CPU
  reads the cost twice (once for its finiteness check and c-transforms, once to build the kernel)
  and the plan once (scaling it and checking it in the same pass).

The MS-FSOT loss keeps its cost as the features (:class:`FeatureCost`): the solver gets the
matrix without gradient, and the loss ``sum(P * C)`` and its gradient have a closed form in the
features, so no (n, m) graph is built.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.train import ot_cpu
from adaptlps.train.config import OT_REG_TYPES

_NONFINITE_COST = "sinkhorn_unbalanced: the cost has non-finite entries"

__all__ = [
    "FeatureCost",
    "MSFSOTResult",
    "SinkhornInfo",
    "fsot_cost",
    "fsot_feature_cost",
    "ms_fsot_loss",
    "sinkhorn_unbalanced",
    "squared_distances",
    "stuff_thing_mask_plan",
]


@dataclass(frozen=True)
class SinkhornInfo:
    """Diagnostics of one :func:`sinkhorn_unbalanced` call.

    Attributes:
        iterations: iterations run.
        error: (S,) final marginal error per problem (max relative violation, see ``tol``).
        converged: whether every problem reached ``tol``.
        absorptions: how many times the kernel was rebuilt.
        log_u: (S, n) reg-scaled log potentials f / reg of the returned plan.
        log_v: (S, m) g / reg.
        omega: the over-relaxation factor in use at the end.
        float64_retry: a float32 solve went non-finite and the problem was solved again in
            float64 (the plan is returned in float32).
    """

    iterations: int
    error: torch.Tensor
    converged: bool
    absorptions: int
    log_u: torch.Tensor
    log_v: torch.Tensor
    omega: float = 1.0
    float64_retry: bool = False


def _pair(reg_m: float | Sequence[float]) -> tuple[float, float]:
    if isinstance(reg_m, int | float):
        return float(reg_m), float(reg_m)
    values = [float(x) for x in reg_m]
    if len(values) == 1:
        return values[0], values[0]
    if len(values) != 2:
        raise ValueError(f"reg_m must be a number or a pair, got {reg_m!r}")
    return values[0], values[1]


def _inv(rho: float) -> float:
    return 0.0 if math.isinf(rho) else 1.0 / rho


def _exponent(rho: float, reg: float) -> float:
    # POT's fi = reg_m / (reg_m + reg); 1 for a hard (balanced) marginal.
    return 1.0 if math.isinf(rho) else rho / (rho + reg)


def sinkhorn_unbalanced(
    a: torch.Tensor,
    b: torch.Tensor,
    cost: torch.Tensor,
    reg: float,
    reg_m: float | Sequence[float],
    max_iter: int = 1000,
    tol: float | None = None,
    *,
    translate: bool = True,
    omega: float | str = "auto",
    absorb_tau: float = 15.0,
    on_fail: str = "warn",
    threads: int | None = None,
    return_info: bool = False,
    reg_type: str = "entropy",
    backend: str = "auto",
) -> torch.Tensor | tuple[torch.Tensor, SinkhornInfo]:
    """Entropic unbalanced OT plan (POT's ``sinkhorn_unbalanced``, ``reg_type`` as there).

    Runs without gradient: the plan is a constant; differentiate ``sum(plan * cost)`` through the
    cost instead (the envelope theorem makes that the gradient of the OT cost's linear term).

    Args:
        a: (n,) or (S, n) non-negative source masses. Zero entries (padding) get zero plan rows.
        b: (m,) or (S, m) non-negative target masses.
        cost: (n, m) or (S, n, m) finite costs, same dtype and device as a and b.
        reg: entropic regularisation (> 0), in the units of the cost.
        reg_m: marginal relaxation (> 0), a number or a pair (source, target); ``inf`` gives a hard
            marginal (``(inf, inf)`` is balanced Sinkhorn).
        max_iter: iteration limit.
        tol: stopping threshold on the marginal error, the largest relative violation of the
            stationarity conditions P 1 = a exp(-f / reg_m1), P^T 1 = b exp(-g / reg_m2) over
            rows and columns (it tracks the plan's own relative error within a small factor);
            default 1e-5 for float32 (whose summation noise is ~1e-6) and 1e-9 for float64.
        translate: take the exact translation step each iteration (faster, same solution).
        omega: over-relaxation factor in (0, 2), or "auto" to tune it online (same solution).
        absorb_tau: absorb the scalings into the potentials when |log u| or |log v| exceeds this.
        on_fail: what to do when ``max_iter`` is reached before ``tol``: "warn" (a RuntimeWarning,
            the plan is still a valid non-negative finite plan), "raise" (AdaptLPSError) or
            "ignore".
        backend: "fused" (CPU only: one compiled pass over the matrix per iteration, see
            ``ot_cpu``), "torch" (torch operations, two matrix-vector products per iteration; any
            device) or "auto" (fused on the CPU, torch elsewhere). Both reach the same plan.
        threads: CPU threads for the matrix passes (default: torch.get_num_threads()). The
            O(n) vector steps always run on one thread: each parallel region costs a thread
            barrier, and on a busy machine a barrier waits for a time slice (measured: exp of a
            4096-vector 1.6 ms on two threads against 4 us on one, with other jobs running).
        return_info: also return a :class:`SinkhornInfo`.
        reg_type: the entropy term's reference measure: ``"entropy"`` the all-ones matrix
            (sum P log P - P), ``"kl"`` the product of the masses, KL(P | a b^T), as in Chizat
            et al. 2018. The latter is the same problem as the former with the cost
            ``C_ij - reg (log a_i + log b_j)`` (the rest is a constant), which is how it is
            solved; ``log_u``/``log_v`` of the info are then those of that shifted cost. With
            uniform masses its plan keeps at most about the marginals' mass, where
            ``"entropy"``'s grows with the sample count.

    Returns:
        The plan, (n, m) or (S, n, m) like ``cost`` (float16/bfloat16 inputs are solved in
        float32 and returned in float32); with ``return_info``, ``(plan, info)``.

    Raises:
        ValueError: on bad shapes or parameters.
        AdaptLPSError: if the plan is not finite (e.g. infinite costs) or on_fail="raise" and the
            solver did not converge.
    """
    if not reg > 0:
        raise ValueError(f"reg must be > 0, got {reg}")
    rho1, rho2 = _pair(reg_m)
    if not (rho1 > 0 and rho2 > 0):
        raise ValueError(f"reg_m must be > 0, got {reg_m!r}")
    if on_fail not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_fail must be warn, raise or ignore, got {on_fail!r}")
    if reg_type not in OT_REG_TYPES:
        raise ValueError(f"reg_type must be one of {OT_REG_TYPES}, got {reg_type!r}")
    if backend not in ("auto", "fused", "torch"):
        raise ValueError(f"backend must be auto, fused or torch, got {backend!r}")
    a, b, cost = (torch.as_tensor(x) for x in (a, b, cost))
    if backend == "fused" and cost.device.type != "cpu":
        raise ValueError(f"the fused backend runs on the CPU, the cost is on {cost.device}")
    fused = backend == "fused" or (backend == "auto" and cost.device.type == "cpu")
    solve = _solve_fused if fused else _solve
    unbatched = cost.dim() == 2
    if unbatched:
        a, b, cost = a[None], b[None], cost[None]
    if cost.dim() != 3 or a.shape != cost.shape[:2] or b.shape != (cost.shape[0], cost.shape[2]):
        raise ValueError(
            f"shapes do not fit: a {tuple(a.shape)}, b {tuple(b.shape)}, cost {tuple(cost.shape)}"
        )
    dtype = cost.dtype if cost.dtype in (torch.float32, torch.float64) else torch.float32
    if math.isinf(rho1) and math.isinf(rho2):
        ma, mb = a.double().sum(-1), b.double().sum(-1)
        if not torch.allclose(ma, mb, rtol=1e-5, atol=0.0):
            raise ValueError("balanced OT (reg_m = inf) needs equal masses sum(a) == sum(b)")
    if tol is None:
        tol = 1e-9 if dtype == torch.float64 else 1e-5
    if not bool(((a > 0).any(-1) & (b > 0).any(-1)).all()):
        raise ValueError("every problem needs some positive mass in both a and b")
    if not fused and not _all_finite(cost):  # the fused solver checks in its first pass
        raise AdaptLPSError(_NONFINITE_COST)

    with torch.no_grad():
        a = a.detach().to(dtype).contiguous()
        b = b.detach().to(dtype).contiguous()
        cost = cost.detach().to(dtype).contiguous()
        if reg_type == "kl":
            cost = cost - reg * (_log_mass(a)[..., :, None] + _log_mass(b)[..., None, :])
        pool = _Threads(threads if cost.device.type == "cpu" else None)
        args = (float(reg), rho1, rho2, max_iter, tol, translate, absorb_tau, omega, pool)
        try:
            plan, info, finite = solve(a, b, cost, *args)
            if dtype == torch.float32 and not finite:
                # Rare float32 breakdowns (a row whose mass underflows again right after an
                # absorption, seen once in a benchmark run): solve again in float64, which has
                # the range to follow the potentials, and hand back float32.
                plan, info, finite = solve(a.double(), b.double(), cost.double(), *args)
                plan = plan.float()
                info = dataclasses.replace(
                    info,
                    error=info.error.float(),
                    log_u=info.log_u.float(),
                    log_v=info.log_v.float(),
                    float64_retry=True,
                )
        finally:
            pool.restore()

    if not finite:
        raise AdaptLPSError("sinkhorn_unbalanced: the plan is not finite (are all costs finite?)")
    if not info.converged:
        message = (
            f"sinkhorn_unbalanced did not converge in {info.iterations} iterations: marginal "
            f"error {info.error.max().item():.2e} > tol {tol:.1e} (reg={reg}, reg_m={reg_m}); "
            "the plan is valid but approximate - raise max_iter or reg"
        )
        if on_fail == "raise":
            raise AdaptLPSError(message)
        if on_fail == "warn":
            warnings.warn(message, RuntimeWarning, stacklevel=2)
    if unbatched:
        plan = plan[0]
        info = dataclasses.replace(info, log_u=info.log_u[0], log_v=info.log_v[0])
    return (plan, info) if return_info else plan


def _log_mass(x: torch.Tensor) -> torch.Tensor:
    # log of the masses; 0 where a mass is 0 (padding: its plan row is 0 whatever its cost).
    return torch.where(x > 0, x.clamp_min(torch.finfo(x.dtype).tiny).log(), 0.0)


def _all_finite(x: torch.Tensor) -> bool:
    # max and min propagate NaN and show +-inf, in two passes without an n x m temporary
    # (torch.isfinite(x).all() makes four and costs 10x more).
    if x.numel() == 0:
        return True
    return bool(torch.isfinite(x.amax()) & torch.isfinite(x.amin()))


class _Threads:
    # One CPU thread for the O(n) vector steps, ``wide`` threads for the O(n m) passes.
    def __init__(self, wide: int | None):
        self.saved = torch.get_num_threads()
        self.wide = self.saved if wide is None else max(1, int(wide))
        self.active = self.wide > 1 or self.saved > 1
        if self.active:
            torch.set_num_threads(1)

    def matmul(self, x, y):
        if not self.active:
            return torch.matmul(x, y)
        torch.set_num_threads(self.wide)
        try:
            return torch.matmul(x, y)
        finally:
            torch.set_num_threads(1)

    def wide_mode(self):
        if self.active:
            torch.set_num_threads(self.wide)

    def narrow_mode(self):
        if self.active:
            torch.set_num_threads(1)

    def restore(self):
        if self.active:
            torch.set_num_threads(self.saved)


def _build(cost, f, g, reg, masks, pool, out):
    # K~_ij = exp((f_i + g_j - C_ij) / reg) in place, without n x m temporaries; 0 on padding.
    fr, gr = f[:, :, None] / reg, g[:, None, :] / reg
    pool.wide_mode()
    try:
        torch.sub(fr, cost, alpha=1.0 / reg, out=out)
        out.add_(gr).exp_()
        if masks is not None:
            out.mul_(masks[0][:, :, None] & masks[1][:, None, :])
    finally:
        pool.narrow_mode()
    return out


def _c_transforms(cost, row_ok, col_ok, padded, pool):
    # Start from the c-transforms (the reg -> 0 limit of the log-domain sweep): every row and every
    # column of the first kernel then has an entry equal to 1, so nothing underflows in float32
    # even where exp(-C / reg) would be 0 everywhere (POT's empty plan).
    pool.wide_mode()
    big = torch.finfo(cost.dtype).max
    f = torch.where(col_ok[:, None, :], cost, big).amin(2) if padded else cost.amin(2)
    f = torch.where(row_ok, f, 0.0)
    g = _col_cmin(cost, f, row_ok if padded else None)
    g = torch.where(col_ok, g, 0.0)
    return f, g


@dataclass
class _Problem:
    # What both solvers derive from the masses and parameters.
    row_ok: torch.Tensor
    col_ok: torch.Tensor
    padded: bool
    log_a: torch.Tensor
    log_b: torch.Tensor
    fi1: float
    fi2: float
    damp1: float
    damp2: float
    inv1: float
    inv2: float
    floor_a: torch.Tensor  # (S, 1)
    floor_b: torch.Tensor

    @classmethod
    def of(cls, a, b, reg, rho1, rho2):
        row_ok, col_ok = a > 0, b > 0
        tiny = torch.finfo(a.dtype).tiny

        def floor(x, ok):
            # Relative marginal errors are taken against max(target, floor): rows carrying less
            # than 1e-6 of an average row's mass are judged in absolute terms, since float32
            # cannot resolve them.
            return (1e-6 * x.sum(1, keepdim=True) / ok.sum(1, keepdim=True).clamp_min(1)).clamp_min(
                tiny
            )

        return cls(
            row_ok=row_ok,
            col_ok=col_ok,
            padded=not bool(row_ok.all() and col_ok.all()),
            # log a with -inf replaced by 0 on padding; padded rows are masked out of every sum.
            log_a=torch.where(row_ok, a.clamp_min(tiny).log(), 0.0),
            log_b=torch.where(col_ok, b.clamp_min(tiny).log(), 0.0),
            fi1=_exponent(rho1, reg),
            fi2=_exponent(rho2, reg),
            # (fi - 1) / reg = -1 / (rho + reg): written this way it has no cancellation.
            damp1=0.0 if math.isinf(rho1) else 1.0 / (rho1 + reg),
            damp2=0.0 if math.isinf(rho2) else 1.0 / (rho2 + reg),
            inv1=_inv(rho1),
            inv2=_inv(rho2),
            floor_a=floor(a, row_ok),
            floor_b=floor(b, col_ok),
        )


def _solve(a, b, cost, reg, rho1, rho2, max_iter, tol, translate, tau, omega, pool):
    # The solver in torch operations (any device): two matrix-vector products per iteration.
    p = _Problem.of(a, b, reg, rho1, rho2)
    row_ok, col_ok, padded, log_a, log_b = p.row_ok, p.col_ok, p.padded, p.log_a, p.log_b
    fi1, fi2, damp1, damp2, inv1, inv2 = p.fi1, p.fi2, p.damp1, p.damp2, p.inv1, p.inv2
    floor_a, floor_b = p.floor_a, p.floor_b
    tiny = torch.finfo(a.dtype).tiny
    mass = a.sum(1)

    def build(f, g, out):
        return _build(cost, f, g, reg, (row_ok, col_ok) if padded else None, pool, out)

    f, g = _c_transforms(cost, row_ok, col_ok, padded, pool)
    kernel = build(f, g, torch.empty_like(cost))
    lu = torch.zeros_like(a)  # log scalings on top of f / reg and g / reg
    lv = torch.zeros_like(b)
    absorptions = 1
    col_err = torch.full_like(mass, math.inf)
    err = torch.full_like(mass, math.inf)
    iterations = 0

    def absorb(f, g, lu, lv):
        f, g = f + reg * lu, g + reg * lv
        return f, g, torch.zeros_like(lu), torch.zeros_like(lv), build(f, g, kernel)

    relax = _Relaxation(omega, max_iter)
    for iterations in range(1, max_iter + 1):
        kv = pool.matmul(kernel, lv.exp()[:, :, None])[:, :, 0]  # (S, n)
        # Marginal error of the current state: rows from this product, columns from the last step.
        row_marg = lu.exp() * kv
        row_target = torch.where(row_ok, a * torch.exp(-(f + reg * lu) * inv1), 0.0)
        row_err = ((row_marg - row_target).abs() / row_target.clamp_min(floor_a)).amax(1)
        err = torch.maximum(row_err, col_err)
        worst = float(err.max())
        if worst < tol:
            iterations -= 1
            break
        w = relax.update(worst, tol)
        if bool(((kv <= tiny) & row_ok).any()):
            # A row's mass underflowed: absorb and recompute the product (rare: entries <= 1).
            f, g, lu, lv, kernel = absorb(f, g, lu, lv)
            absorptions += 1
            kv = pool.matmul(kernel, lv.exp()[:, :, None])[:, :, 0]
        new_lu = fi1 * (log_a - kv.clamp_min(tiny).log()) - damp1 * f
        lu = torch.where(row_ok, w * new_lu + (1.0 - w) * lu, 0.0)

        ktu = pool.matmul(lu.exp()[:, None, :], kernel)[:, 0, :]  # (S, m)
        if bool(((ktu <= tiny) & col_ok).any()):
            f, g, lu, lv, kernel = absorb(f, g, lu, lv)
            absorptions += 1
            ktu = pool.matmul(lu.exp()[:, None, :], kernel)[:, 0, :]
        new_lv = fi2 * (log_b - ktu.clamp_min(tiny).log()) - damp2 * g
        lv = torch.where(col_ok, w * new_lv + (1.0 - w) * lv, 0.0)
        col_marg = lv.exp() * ktu
        col_target = torch.where(col_ok, b * torch.exp(-(g + reg * lv) * inv2), 0.0)

        shift = torch.zeros_like(mass)
        if translate and (inv1 + inv2) > 0:
            # Best shift t of (f + t, g - t): <a, e^{-(f+t)/rho1}> = <b, e^{-(g-t)/rho2}>.
            log_ma = _masked_lse(log_a - (f + reg * lu) * inv1, row_ok)
            log_mb = _masked_lse(log_b - (g + reg * lv) * inv2, col_ok)
            shift = torch.nan_to_num(
                (log_ma - log_mb) / (inv1 + inv2), nan=0.0, posinf=0.0, neginf=0.0
            )
            lu = torch.where(row_ok, lu + shift[:, None] / reg, 0.0)
            lv = torch.where(col_ok, lv - shift[:, None] / reg, 0.0)
        # The plan does not move with the shift, the column target does, by exp(shift / rho2).
        col_target = col_target * torch.exp(shift[:, None] * inv2)
        col_err = ((col_marg - col_target).abs() / col_target.clamp_min(floor_b)).amax(1)

        if bool((lu.abs() > tau).any() or (lv.abs() > tau).any()):
            f, g, lu, lv, kernel = absorb(f, g, lu, lv)
            absorptions += 1

    converged = bool((err < tol).all())
    info_omega = relax.omega
    eu, ev = lu.exp()[:, :, None], lv.exp()[:, None, :]
    pool.wide_mode()
    plan = kernel.mul_(eu).mul_(ev)
    info = SinkhornInfo(
        iterations=iterations,
        error=err,
        converged=converged,
        absorptions=absorptions,
        log_u=(f + reg * lu) / reg,
        log_v=(g + reg * lv) / reg,
        omega=info_omega,
    )
    return plan, info, _all_finite(plan)


def _solve_fused(a, b, cost, reg, rho1, rho2, max_iter, tol, translate, tau, omega, pool):
    # The same iteration on the CPU with one pass over the matrix per iteration (ot_cpu.py). The
    # relaxation factor of an iteration comes from the error measured in the previous one (the
    # sweep updates u while it measures): the same fixed point, and in bench_ot the same
    # iteration counts as _solve (17, 18, 17 at n = 1024, 2048, 4096).
    p = _Problem.of(a, b, reg, rho1, rho2)
    masks = (p.row_ok, p.col_ok) if p.padded else None
    vec = {k: getattr(p, k).numpy() for k in ("row_ok", "col_ok", "log_a", "log_b")}
    chunks = ot_cpu.row_chunks(cost.numpy(), pool.wide)
    # One read of the cost checks it and gives the c-transforms (see _c_transforms).
    f, g, finite = ot_cpu.parallel_c_transforms(
        chunks, cost.numpy(), vec["row_ok"], vec["col_ok"], p.padded
    )
    if not finite:
        raise AdaptLPSError(_NONFINITE_COST)
    kernel = torch.empty_like(cost)
    # numpy views of the same memory: the kernel is rebuilt in place, read by numba.
    K = kernel.numpy()

    def build():
        if K.dtype == np.float32:  # one compiled pass (ot_cpu.build_kernel)
            ot_cpu.parallel_build_kernel(chunks, cost.numpy(), f, g, reg, vec["row_ok"],
                                         vec["col_ok"], p.padded, K)  # fmt: skip
        else:
            _build(cost, torch.from_numpy(f), torch.from_numpy(g), reg, masks, pool, kernel)

    build()
    a_np, b_np = a.numpy(), b.numpy()
    floor_a, floor_b = p.floor_a[:, 0].numpy(), p.floor_b[:, 0].numpy()
    S, n, m = K.shape
    lu, lv = np.zeros((S, n), K.dtype), np.zeros((S, m), K.dtype)
    ktu, row_err = np.empty((S, m), K.dtype), np.empty(S, np.float64)
    col_err, err = np.full(S, np.inf), np.full(S, np.inf)
    absorptions, iterations = 1, 0

    def absorb():
        nonlocal absorptions
        f[:] += reg * lu
        g[:] += reg * lv
        lu[:], lv[:] = 0.0, 0.0
        build()
        absorptions += 1

    def sweep(w, strict):
        args = (K, lu, lv, f, vec["log_a"], a_np, vec["row_ok"], floor_a, reg, p.inv1, p.fi1)
        return ot_cpu.parallel_sweep(chunks, (*args, p.damp1), w, strict, ktu, row_err)

    def finish(w, strict):
        return ot_cpu.finish(
            ktu, lu, lv, f, g, vec["log_a"], vec["log_b"], b_np, vec["row_ok"], vec["col_ok"],
            floor_b, reg, p.inv1, p.inv2, p.fi2, p.damp2, w, translate, strict, col_err,
        )  # fmt: skip

    relax = _Relaxation(omega, max_iter)
    if len(chunks) == 1 and K.dtype == np.float32:
        # One thread: the loop below, compiled whole (ot_cpu.solve_serial).
        iterations, absorptions = ot_cpu.solve_serial(
            K, cost.numpy(), f, g, lu, lv, ktu, row_err, col_err, err, vec["log_a"],
            vec["log_b"], a_np, b_np, vec["row_ok"], vec["col_ok"], p.padded, floor_a, floor_b,
            reg, p.inv1, p.inv2, p.fi1, p.fi2, p.damp1, p.damp2, translate, tau, tol, max_iter,
            relax.state, relax.history,
        )  # fmt: skip
    else:  # the kernels split between threads (or float64): the same loop in Python
        w = relax.omega
        for iterations in range(1, max_iter + 1):
            saved = lu.copy()
            if not sweep(w, True):
                # A row's mass underflowed: absorb and sweep again (rare: entries <= 1).
                lu[:] = saved
                absorb()
                saved = lu.copy()
                sweep(w, False)
            err = np.maximum(row_err, col_err)
            worst = float(err.max())
            if worst < tol:
                lu[:] = saved  # the state the error was measured on
                iterations -= 1
                break
            biggest = finish(w, True)
            if biggest < 0:
                absorb()  # a column's mass underflowed: absorb and recompute the sums
                ot_cpu.column_sums(K, lu, vec["row_ok"], ktu)
                biggest = finish(w, False)
            if biggest > tau:
                absorb()
            w = relax.update(worst, tol)

    finite = ot_cpu.parallel_scale_plan(chunks, K, lu, lv)
    f_t, g_t = torch.from_numpy(f + reg * lu), torch.from_numpy(g + reg * lv)
    info = SinkhornInfo(
        iterations=iterations,
        error=torch.from_numpy(err).to(a.dtype),
        converged=bool((err < tol).all()),
        absorptions=absorptions,
        log_u=f_t / reg,
        log_v=g_t / reg,
        omega=relax.omega,
    )
    return kernel, info, finite


def _col_cmin(cost, f, row_ok, chunk=512):
    # g_j = min_i (C_ij - f_i), in row chunks so that no n x m temporary is made.
    out = None
    for start in range(0, cost.shape[1], chunk):
        block = cost[:, start : start + chunk] - f[:, start : start + chunk, None]
        if row_ok is not None:
            block = block.masked_fill(~row_ok[:, start : start + chunk, None], math.inf)
        low = block.amin(1)
        out = low if out is None else torch.minimum(out, low)
    return out


def _masked_lse(x, ok):
    return torch.logsumexp(x.masked_fill(~ok, -math.inf), dim=1)


class _Relaxation:
    """The over-relaxation factor: fixed, or tuned online from the observed convergence rate.

    Sinkhorn is block Gauss-Seidel on a two-block (bipartite) system, so near the solution Young's
    SOR theory applies: with the Gauss-Seidel rate q, the best factor is 2 / (1 + sqrt(1 - q)) and
    the over-relaxed rate then is omega - 1 (Thibault et al. 2017, "Overrelaxed Sinkhorn-Knopp").
    "auto" runs ``first`` plain steps, estimates q from the marginal error's decay over the last
    of them, and re-estimates it every ``window`` steps from the observed rate r of the relaxed
    iteration (SOR's eigenvalue relation (r + omega - 1)^2 = r omega^2 q). The factor only
    grows while the iteration is under-relaxed (r > omega - 1). Any sign of divergence (the
    error 10x above its best) drops back to plain steps, which converge from anywhere, so the
    fixed point is never at risk.

    The first estimate after 4 steps rather than after 12 (as it was): on 960 problems
    (n = 256-2048, reg 0.01-0.2, reg_m 0.3-10, both reg_types, tol 1e-5 and 1e-4) 4-14% fewer
    iterations in all, fewer in 63% of them and more in 5-7% (by up to 1.5x, once 4.6x; all at
    reg <= 0.02, where the error decays unevenly).

    The steps are ``ot_cpu.relax_update`` (compiled, so that the CPU solver's serial loop runs
    them too); this class holds their state.
    """

    def __init__(
        self, omega: float | str, max_iter: int, window: int = 6, cap: float = 1.9, first: int = 4
    ):
        auto = omega == "auto"
        if not auto and not 0.0 < float(omega) < 2.0:
            raise ValueError(f"omega must be in (0, 2) or 'auto', got {omega!r}")
        if not (first >= 3 and window >= 1):
            raise ValueError(f"first must be >= 3 and window >= 1, got {first} and {window}")
        self.state = np.zeros(ot_cpu.RELAX_STATE)
        self.state[ot_cpu.RELAX_OMEGA] = 1.0 if auto else float(omega)
        self.state[ot_cpu.RELAX_BEST] = math.inf
        self.state[ot_cpu.RELAX_AUTO] = float(auto)
        self.state[ot_cpu.RELAX_WINDOW] = window
        self.state[ot_cpu.RELAX_CAP] = cap
        self.state[ot_cpu.RELAX_FIRST] = first
        self.history = np.zeros(max_iter + 1)

    @property
    def omega(self) -> float:
        return float(self.state[ot_cpu.RELAX_OMEGA])

    def update(self, err: float, tol: float) -> float:
        return ot_cpu.relax_update(self.state, self.history, float(err), float(tol))


# --- the MS-FSOT loss -------------------------------------------------------------------------


def squared_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances, differentiable, in float32 (or float64).

    Args:
        x: (n, d).
        y: (m, d).

    Returns:
        (n, m), clamped at 0 (the expansion ||x||^2 + ||y||^2 - 2 x.y can round below it).
    """
    dtype = torch.float64 if x.dtype == torch.float64 else torch.float32
    # Under CUDA autocast the product would run in bfloat16, far too coarse for distances.
    with torch.autocast(device_type=x.device.type, enabled=False):
        x, y = x.to(dtype), y.to(dtype)
        d = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    return d.clamp_min(0.0)


def fsot_cost(
    src_features: torch.Tensor,
    tgt_features: torch.Tensor,
    src_pre_logits: torch.Tensor | None = None,
    tgt_pre_logits: torch.Tensor | None = None,
) -> torch.Tensor:
    """The MS-FSOT cost c(i, j) = ||psi_s,i - psi_t,j||^2 + ||y_s,i - y_t,j||^2 (paper eq. 1).

    Each term is divided by its number of channels (a mean squared difference per channel), so
    the two terms weigh alike and the cost's scale does not depend on the network's width.

    Args:
        src_features: (n, C) source features at the sampled locations.
        tgt_features: (m, C) target features.
        src_pre_logits: (n, D) source outputs before the classifier, at the same locations, or
            None to use the features alone.
        tgt_pre_logits: (m, D).

    Returns:
        (n, m) float32 cost with gradient.
    """
    cost = squared_distances(src_features, tgt_features) / src_features.shape[1]
    if src_pre_logits is not None and tgt_pre_logits is not None:
        cost = cost + squared_distances(src_pre_logits, tgt_pre_logits) / src_pre_logits.shape[1]
    return cost


@dataclass(frozen=True)
class FeatureCost:
    """The cost of :func:`fsot_cost` kept as its feature matrices, for a cheap loss and gradient.

    Each term ``||x_i - y_j||^2 / c`` is a squared distance between the rows scaled by
    ``1 / sqrt(c)``, so the whole cost is one squared distance between the concatenated scaled
    rows, ``z_x`` and ``z_y``. The solver's matrix is then a single product of augmented rows,
    ``[-2 z_x, |z_x|^2, 1] [z_y, 1, |z_y|^2]^T`` (:meth:`matrix`, no gradient), and with the plan
    a constant the loss has a closed form in the features,
    ``sum(P * C) = r . |z_x|^2 + s . |z_y|^2 - 2 <z_x, P z_y>`` with ``r = P 1`` and
    ``s = P^T 1`` (:meth:`transport`): autograd walks back two (n, m) x (m, c) products instead of
    the (n, m) temporaries of an explicit cost.

    Attributes:
        terms: ((x, y), ...): the (n, c_k) source and (m, c_k) target rows of each term.
    """

    terms: tuple[tuple[torch.Tensor, torch.Tensor], ...]

    @property
    def shape(self) -> tuple[int, int]:
        """(n, m) of the cost matrix."""
        x, y = self.terms[0]
        return (x.shape[0], y.shape[0])

    def numel(self) -> int:
        """The number of cost entries, n * m (as a tensor's ``numel``)."""
        n, m = self.shape
        return n * m

    def _rows(self, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        # The concatenated rows, each term scaled by 1 / sqrt(its channels).
        zx = torch.cat([x.to(dtype) / math.sqrt(x.shape[1]) for x, _ in self.terms], 1)
        zy = torch.cat([y.to(dtype) / math.sqrt(y.shape[1]) for _, y in self.terms], 1)
        return zx, zy

    def matrix(self) -> torch.Tensor:
        """The (n, m) cost, detached: what :func:`fsot_cost` returns, without its graph."""
        x0 = self.terms[0][0]
        dtype = torch.float64 if x0.dtype == torch.float64 else torch.float32
        with torch.no_grad(), torch.autocast(device_type=x0.device.type, enabled=False):
            zx, zy = self._rows(dtype)
            nx, ny = (zx * zx).sum(1, keepdim=True), (zy * zy).sum(1, keepdim=True)
            left = torch.cat([-2.0 * zx, nx, torch.ones_like(nx)], 1)
            right = torch.cat([zy, torch.ones_like(ny), ny], 1)
            return (left @ right.T).clamp_min_(0.0)

    def transport(self, plan: torch.Tensor) -> torch.Tensor:
        """sum(plan * cost) with gradient to the features (none to the plan)."""
        plan = plan.detach()
        with torch.autocast(device_type=plan.device.type, enabled=False):
            zx, zy = self._rows(plan.dtype)
            return (
                plan.sum(1) @ (zx * zx).sum(1)
                + plan.sum(0) @ (zy * zy).sum(1)
                - 2.0 * (zx * (plan @ zy)).sum()
            )


def fsot_feature_cost(
    src_features: torch.Tensor,
    tgt_features: torch.Tensor,
    src_pre_logits: torch.Tensor | None = None,
    tgt_pre_logits: torch.Tensor | None = None,
) -> FeatureCost:
    """:func:`fsot_cost` as a :class:`FeatureCost` (same arguments; same loss and gradient)."""
    terms = [(src_features, tgt_features)]
    if src_pre_logits is not None and tgt_pre_logits is not None:
        terms.append((src_pre_logits, tgt_pre_logits))
    return FeatureCost(tuple(terms))


def stuff_thing_mask_plan(
    plan: torch.Tensor, src_thing: torch.Tensor, tgt_thing: torch.Tensor
) -> torch.Tensor:
    """Zero the plan between stuff and thing samples and renormalise it to its former mass.

    Args:
        plan: (n, m) plan.
        src_thing: (n,) bool, the source samples of thing classes.
        tgt_thing: (m,) bool.

    Returns:
        (n, m): the plan on same-kind pairs only, scaled so its total mass is unchanged (left
        all zero if no same-kind pair carries mass).
    """
    allowed = src_thing[:, None] == tgt_thing[None, :]
    masked = plan * allowed
    kept = masked.sum()
    scale = torch.where(kept > 0, plan.sum() / kept.clamp_min(torch.finfo(plan.dtype).tiny), 0.0)
    return masked * scale


@dataclass(frozen=True)
class MSFSOTResult:
    """The MS-FSOT loss and its parts.

    Attributes:
        loss: scalar, sum over scales of weight * sum(plan * cost), with gradient through costs.
        per_scale: (S,) the unweighted losses, detached.
        mass: (S,) the total mass of each plan (< 1 where the unbalanced plan destroyed mass).
        info: the solver's diagnostics for the batched problem.
    """

    loss: torch.Tensor
    per_scale: torch.Tensor
    mass: torch.Tensor
    info: SinkhornInfo | None


def ms_fsot_loss(
    costs: Sequence[torch.Tensor | FeatureCost],
    reg: float,
    reg_m: float | Sequence[float],
    weights: Sequence[float] | None = None,
    src_thing: Sequence[torch.Tensor] | None = None,
    tgt_thing: Sequence[torch.Tensor] | None = None,
    max_iter: int = 1000,
    tol: float | None = None,
    reg_type: str = "entropy",
) -> MSFSOTResult:
    """Multi-scale feature-space unbalanced OT loss (paper eq. 2's second term).

    All scales are solved in one batched Sinkhorn call (padding with zero masses). Masses are
    uniform, 1/n and 1/m. The solver sees each cost divided by its (detached) mean over the real
    entries, so ``reg`` is relative to the typical cost and means the same at every scale and
    every stage of training; the loss uses the cost itself, sum(plan * cost), and its gradient
    reaches the features through the cost only (the plan is a constant).

    Args:
        costs: one (n_s, m_s) cost per scale, with gradient (e.g. from :func:`fsot_cost`), or
            a :class:`FeatureCost` (the same loss and gradient, faster).
        reg: entropic regularisation, relative to the mean cost.
        reg_m: marginal relaxation, relative to the mean cost as well.
        weights: one weight per scale (default 1).
        src_thing: per scale (n_s,) bool thing flags of the source samples; with ``tgt_thing``
            the plans are masked between stuff and thing and renormalised.
        tgt_thing: per scale (m_s,) bool.
        max_iter: solver iteration limit.
        tol: solver tolerance (default by dtype).
        reg_type: the entropy term's reference measure (see :func:`sinkhorn_unbalanced`).

    Returns:
        An MSFSOTResult.
    """
    S = len(costs)
    weights = [1.0] * S if weights is None else list(weights)
    if len(weights) != S:
        raise ValueError(f"{S} costs but {len(weights)} weights")
    live = [s for s in range(S) if costs[s].numel() > 0]
    device = _device(costs[0]) if S else torch.device("cpu")
    per_scale = torch.zeros(S, device=device)
    mass = torch.zeros(S, device=device)
    if not live:
        return MSFSOTResult(torch.zeros((), device=device), per_scale, mass, None)
    n_max = max(costs[s].shape[0] for s in live)
    m_max = max(costs[s].shape[1] for s in live)
    matrices = {s: _cost_matrix(costs[s]) for s in live}
    dtype = torch.float64 if matrices[live[0]].dtype == torch.float64 else torch.float32
    padded = torch.zeros((len(live), n_max, m_max), dtype=dtype, device=device)
    a = torch.zeros((len(live), n_max), dtype=dtype, device=device)
    b = torch.zeros((len(live), m_max), dtype=dtype, device=device)
    for k, s in enumerate(live):
        c = matrices[s].to(dtype)
        n, m = c.shape
        padded[k, :n, :m] = c / c.mean().clamp_min(torch.finfo(dtype).tiny)
        a[k, :n] = 1.0 / n
        b[k, :m] = 1.0 / m
    plan, info = sinkhorn_unbalanced(
        a,
        b,
        padded,
        reg,
        reg_m,
        max_iter=max_iter,
        tol=tol,
        return_info=True,
        on_fail="warn",
        reg_type=reg_type,
    )
    total = torch.zeros((), device=device, dtype=dtype)
    for k, s in enumerate(live):
        n, m = costs[s].shape
        p = plan[k, :n, :m]
        if src_thing is not None and tgt_thing is not None:
            p = stuff_thing_mask_plan(p, src_thing[s], tgt_thing[s])
        cost = costs[s]
        value = cost.transport(p) if isinstance(cost, FeatureCost) else (p * cost.to(dtype)).sum()
        total = total + weights[s] * value
        per_scale[s] = value.detach().float()
        mass[s] = p.sum().float()
    return MSFSOTResult(total.float(), per_scale, mass, info)


def _device(cost: torch.Tensor | FeatureCost) -> torch.device:
    return cost.terms[0][0].device if isinstance(cost, FeatureCost) else cost.device


def _cost_matrix(cost: torch.Tensor | FeatureCost) -> torch.Tensor:
    return cost.matrix() if isinstance(cost, FeatureCost) else cost.detach()
