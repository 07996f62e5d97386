"""Unbalanced optimal transport in pure torch: the solver and the MS-FSOT loss.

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
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from adaptlps.shared.errors import AdaptLPSError
from adaptlps.train.config import OT_REG_TYPES

__all__ = [
    "MSFSOTResult",
    "SinkhornInfo",
    "fsot_cost",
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
    a, b, cost = (torch.as_tensor(x) for x in (a, b, cost))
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
    if not _all_finite(cost):
        raise AdaptLPSError("sinkhorn_unbalanced: the cost has non-finite entries")

    with torch.no_grad():
        a = a.detach().to(dtype)
        b = b.detach().to(dtype)
        cost = cost.detach().to(dtype)
        if reg_type == "kl":
            cost = cost - reg * (_log_mass(a)[..., :, None] + _log_mass(b)[..., None, :])
        pool = _Threads(threads if cost.device.type == "cpu" else None)
        args = (float(reg), rho1, rho2, max_iter, tol, translate, absorb_tau, omega, pool)
        try:
            plan, info = _solve(a, b, cost, *args)
            if dtype == torch.float32 and not _all_finite(plan):
                # Rare float32 breakdowns (a row whose mass underflows again right after an
                # absorption, seen once in a benchmark run): solve again in float64, which has
                # the range to follow the potentials, and hand back float32.
                plan, info = _solve(a.double(), b.double(), cost.double(), *args)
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

    if not _all_finite(plan):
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


def _solve(a, b, cost, reg, rho1, rho2, max_iter, tol, translate, tau, omega, pool):
    row_ok, col_ok = a > 0, b > 0
    padded = not bool(row_ok.all() and col_ok.all())
    tiny = torch.finfo(a.dtype).tiny
    # log a with -inf replaced by 0 on padding; padded rows are masked out of every sum.
    log_a = torch.where(row_ok, a.clamp_min(tiny).log(), 0.0)
    log_b = torch.where(col_ok, b.clamp_min(tiny).log(), 0.0)
    fi1, fi2 = _exponent(rho1, reg), _exponent(rho2, reg)
    # (fi - 1) / reg = -1 / (rho + reg): written this way it has no cancellation.
    damp1 = 0.0 if math.isinf(rho1) else 1.0 / (rho1 + reg)
    damp2 = 0.0 if math.isinf(rho2) else 1.0 / (rho2 + reg)
    inv1, inv2 = _inv(rho1), _inv(rho2)
    # Relative marginal errors are taken against max(target, floor): rows carrying less than 1e-6
    # of an average row's mass are judged in absolute terms, since float32 cannot resolve them.
    floor_a = (1e-6 * a.sum(1, keepdim=True) / row_ok.sum(1, keepdim=True).clamp_min(1)).clamp_min(
        tiny
    )
    floor_b = (1e-6 * b.sum(1, keepdim=True) / col_ok.sum(1, keepdim=True).clamp_min(1)).clamp_min(
        tiny
    )
    mass = a.sum(1)
    big = torch.finfo(a.dtype).max

    def build(f, g, out):
        # K~_ij = exp((f_i + g_j - C_ij) / reg) in place, without n x m temporaries.
        fr, gr = f[:, :, None] / reg, g[:, None, :] / reg
        pool.wide_mode()
        try:
            torch.mul(cost, -1.0 / reg, out=out)
            out.add_(fr).add_(gr).exp_()
            if padded:
                out.mul_(row_ok[:, :, None] & col_ok[:, None, :])
        finally:
            pool.narrow_mode()
        return out

    # Start from the c-transforms (the reg -> 0 limit of the log-domain sweep): every row and every
    # column of the first kernel then has an entry equal to 1, so nothing underflows in float32
    # even where exp(-C / reg) would be 0 everywhere (POT's empty plan).
    pool.wide_mode()
    f = torch.where(col_ok[:, None, :], cost, big).amin(2) if padded else cost.amin(2)
    f = torch.where(row_ok, f, 0.0)
    g = _col_cmin(cost, f, row_ok if padded else None)
    g = torch.where(col_ok, g, 0.0)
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

    relax = _Relaxation(omega)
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
    return plan, info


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
    "auto" runs plain steps first, estimates q from the marginal error's decay, and re-estimates
    it every ``window`` steps from the observed rate r of the relaxed iteration (SOR's eigenvalue
    relation (r + omega - 1)^2 = r omega^2 q). The factor only grows while the iteration is
    under-relaxed (r > omega - 1). Any sign of divergence (the error 10x above its best) drops back
    to plain steps, which converge from anywhere, so the fixed point is never at risk.
    """

    def __init__(self, omega: float | str, window: int = 6, cap: float = 1.9):
        self.auto = omega == "auto"
        if not self.auto and not 0.0 < float(omega) < 2.0:
            raise ValueError(f"omega must be in (0, 2) or 'auto', got {omega!r}")
        self.omega = 1.0 if self.auto else float(omega)
        self.window, self.cap = window, cap
        self.history: list[float] = []
        self.best = math.inf
        self.safe = False

    def update(self, err: float, tol: float) -> float:
        self.history.append(err)
        self.best = min(self.best, err)
        if err > 10.0 * self.best and self.omega != 1.0:
            self.omega, self.safe = 1.0, True
            return self.omega
        k = len(self.history)
        if not self.auto or self.safe or k % self.window or k <= self.window + 1:
            return self.omega
        if err < 100.0 * tol:
            return self.omega  # near the float floor the decay is noise, keep what works
        old = self.history[-1 - self.window]
        if not (0.0 < err < old):
            return self.omega
        r = (err / old) ** (1.0 / self.window)
        if r <= self.omega - 1.0 + 0.02:
            return self.omega  # already at (or past) the optimum: the rate is omega - 1
        q = ((r + self.omega - 1.0) / self.omega) ** 2 / r
        q = min(max(q, 0.0), 0.9999)
        self.omega = min(self.cap, max(self.omega, 2.0 / (1.0 + math.sqrt(1.0 - q))))
        return self.omega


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
    costs: Sequence[torch.Tensor],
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
        costs: one (n_s, m_s) cost per scale, with gradient (e.g. from :func:`fsot_cost`).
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
    device = costs[0].device if S else torch.device("cpu")
    per_scale = torch.zeros(S, device=device)
    mass = torch.zeros(S, device=device)
    if not live:
        return MSFSOTResult(torch.zeros((), device=device), per_scale, mass, None)
    n_max = max(costs[s].shape[0] for s in live)
    m_max = max(costs[s].shape[1] for s in live)
    dtype = torch.float64 if costs[live[0]].dtype == torch.float64 else torch.float32
    padded = torch.zeros((len(live), n_max, m_max), dtype=dtype, device=device)
    a = torch.zeros((len(live), n_max), dtype=dtype, device=device)
    b = torch.zeros((len(live), m_max), dtype=dtype, device=device)
    for k, s in enumerate(live):
        c = costs[s].detach().to(dtype)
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
        value = (p * costs[s].to(dtype)).sum()
        total = total + weights[s] * value
        per_scale[s] = value.detach().float()
        mass[s] = p.sum().float()
    return MSFSOTResult(total.float(), per_scale, mass, info)
