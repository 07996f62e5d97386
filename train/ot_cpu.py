"""The CPU kernels of the unbalanced Sinkhorn solver: one pass over the matrix per iteration.

An iteration of :func:`adaptlps.train.ot.sinkhorn_unbalanced` needs the row sums ``K v`` (to update
``u``) and then the column sums ``K^T u`` with the *new* ``u``. Two matrix-vector products read the
matrix twice; here one sweep does both. Row ``i`` is read once: its dot product with ``v`` gives
``(K v)_i``, the row's new ``u_i`` follows at once, and the row, still in the L1 cache, is added
``u_i`` times into the column sums. The iterates are those of the two-product scheme (a Gauss-Seidel
sweep updates ``u`` from the old ``v`` and ``v`` from the new ``u`` either way), at half the memory
traffic, and the O(n) steps between the products run inside the same compiled loop instead of as
dozens of small torch operations.

Once the matrix outgrows the last-level cache the sweep is bound by memory bandwidth, and the rows
are split between threads (each with its own column sums, added at the end): the kernels release
the GIL.

Conventions: ``K`` is (S, n, m) and C-contiguous, float32 or float64; every vector is (S, n) or
(S, m) of the same dtype; ``row_ok``/``col_ok`` are bool masks of the real (non-padding) entries.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from numba.extending import overload

# reassoc lets LLVM vectorise the dot product (a sum in another order, as BLAS sums); contract
# fuses multiply-adds. Neither touches the NaN/inf semantics the checks below rely on.
_FAST = {"reassoc", "contract"}


# Rows are swept in blocks of this many: their dot products share one read of v, their column
# updates one read and write of the column sums (measured, one thread: 1024 x 1024 0.20 -> 0.14
# ms a sweep, 2048 x 2048 1.37 -> 0.66 ms; blocks of 8 were no faster than 4).
_BLOCK = 4


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def sweep(
    K, lu, lv, f, log_a, a, row_ok, floor_a, reg, inv1, fi1, damp1, w, strict, r0, r1, ktu, row_err
):
    """Rows r0..r1 of every problem: row errors, the relaxed u update, the column sums with it.

    Writes lu (rows r0..r1), ktu (S, m) = sum over these rows of exp(lu_i) K_i (zeroed first) and
    row_err (S,) = the largest relative row-marginal violation of the state before the update.
    Where a real row's product underflowed it returns False: at once if ``strict`` (the caller
    absorbs and sweeps again from its copy of lu), else after the sweep, the product taken as
    the smallest normal number.

    Every u_i depends on v alone, so the rows go in blocks of ``_BLOCK``: the block's products,
    then its u updates, then its rows added into the column sums together.
    """
    S, _, m = K.shape
    tiny = np.finfo(K.dtype).tiny
    zero = K.dtype.type(0.0)
    underflow = False
    kvs = np.zeros(_BLOCK, K.dtype)
    scales = np.zeros(_BLOCK, K.dtype)
    for s in range(S):
        ev = np.exp(lv[s])
        acc = ktu[s]
        acc[:] = 0.0
        worst = 0.0
        for i0 in range(r0, r1, _BLOCK):
            nb = min(_BLOCK, r1 - i0)
            # A whole block of real rows takes the blocked path, the rest goes row by row.
            whole = nb == _BLOCK
            for b in range(nb):
                whole = whole and row_ok[s, i0 + b]
            if whole:
                q0, q1, q2, q3 = K[s, i0], K[s, i0 + 1], K[s, i0 + 2], K[s, i0 + 3]
                k0 = k1 = k2 = k3 = zero
                for j in range(m):
                    e = ev[j]
                    k0 += q0[j] * e
                    k1 += q1[j] * e
                    k2 += q2[j] * e
                    k3 += q3[j] * e
                kvs[0], kvs[1], kvs[2], kvs[3] = k0, k1, k2, k3
            else:
                for b in range(nb):
                    kvs[b] = zero
                    if not row_ok[s, i0 + b]:
                        continue
                    row = K[s, i0 + b]
                    kv = zero
                    for j in range(m):
                        kv += row[j] * ev[j]
                    kvs[b] = kv
            for b in range(nb):
                i = i0 + b
                scales[b] = 0.0
                if not row_ok[s, i]:
                    continue
                kv = kvs[b]
                # Marginal error of the current state: P 1 = a exp(-f / rho1) (see ot.py).
                target = a[s, i] * math.exp(-(f[s, i] + reg * lu[s, i]) * inv1)
                err = abs(math.exp(lu[s, i]) * kv - target) / max(target, floor_a[s])
                if err > worst or err != err:
                    worst = err
                if kv <= tiny:
                    if strict:
                        return False
                    underflow = True
                    kv = tiny
                new = fi1 * (log_a[s, i] - math.log(kv)) - damp1 * f[s, i]
                lu[s, i] = w * new + (1.0 - w) * lu[s, i]
                scales[b] = math.exp(lu[s, i])
            if whole:
                c0, c1, c2, c3 = scales[0], scales[1], scales[2], scales[3]
                for j in range(m):
                    acc[j] += (c0 * q0[j] + c1 * q1[j]) + (c2 * q2[j] + c3 * q3[j])
            else:
                for b in range(nb):
                    if row_ok[s, i0 + b]:
                        row, c = K[s, i0 + b], scales[b]
                        for j in range(m):
                            acc[j] += c * row[j]
        row_err[s] = worst
    return not underflow


@numba.njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _add_scaled(acc, row, log_scale):
    # acc += exp(log_scale) * row: a row's share of the column sums.
    scale = row.dtype.type(math.exp(log_scale))
    for j in range(row.shape[0]):
        acc[j] += scale * row[j]


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def column_sums(K, lu, row_ok, ktu):
    """The column sums alone: ktu (S, m) = sum_i exp(lu_i) K_i over the real rows."""
    S, n, _ = K.shape
    for s in range(S):
        ktu[s, :] = 0.0
        for i in range(n):
            if row_ok[s, i]:
                _add_scaled(ktu[s], K[s, i], lu[s, i])


@numba.njit(cache=True, nogil=True)
def finish(
    ktu, lu, lv, f, g, log_a, log_b, b, row_ok, col_ok, floor_b, reg, inv1, inv2, fi2, damp2, w,
    translate, strict, col_err,
):  # fmt: skip
    """The v update from the column sums, the translation step and the column errors.

    Returns -1 where a real column's sum underflowed and ``strict`` (nothing written: the caller
    absorbs and calls again; otherwise such a sum is taken as the smallest normal number), else
    the largest |lu| or |lv| after the step (the absorption test).
    """
    S, m = lv.shape
    n = lu.shape[1]
    dt = lv.dtype
    tiny = np.finfo(ktu.dtype).tiny
    for s in range(S):
        for j in range(m):
            if col_ok[s, j] and ktu[s, j] <= tiny:
                if strict:
                    return -1.0
                ktu[s, j] = tiny
    x_rows, e_rows = np.empty(n, dt), np.empty(n, dt)
    x_cols, e_cols, e_lv = np.empty(m, dt), np.empty(m, dt), np.empty(m, dt)
    bits = np.empty(max(n, m), np.int32)
    biggest = 0.0
    for s in range(S):
        for j in range(m):
            if col_ok[s, j]:
                new = fi2 * (log_b[s, j] - math.log(ktu[s, j])) - damp2 * g[s, j]
                lv[s, j] = w * new + (1.0 - w) * lv[s, j]
            else:
                lv[s, j] = 0.0
        vexp(lv[s], e_lv, bits)
        # The column targets b e^{-(g + reg lv) / rho2} as e^{top} e_cols, e_cols <= 1: the same
        # terms give the log of the target mass for the translation step.
        top_b = _exponents(log_b[s], g[s], lv[s], col_ok[s], reg, inv2, x_cols)
        vexp(x_cols, e_cols, bits)
        shift = 0.0
        if translate and inv1 + inv2 > 0.0:
            # Best shift t of (f + t, g - t): <a, e^{-(f+t)/rho1}> = <b, e^{-(g-t)/rho2}>.
            top_a = _exponents(log_a[s], f[s], lu[s], row_ok[s], reg, inv1, x_rows)
            vexp(x_rows, e_rows, bits)
            la = top_a + math.log(_masked_sum(e_rows, row_ok[s]))
            lb = top_b + math.log(_masked_sum(e_cols, col_ok[s]))
            shift = (la - lb) / (inv1 + inv2)
            if not math.isfinite(shift):
                shift = 0.0
            for i in range(n):
                if row_ok[s, i]:
                    lu[s, i] += shift / reg
        # The plan does not move with the shift; the column target does, by exp(shift / rho2).
        scale = math.exp(top_b + shift * inv2)
        worst = 0.0
        for j in range(m):
            if not col_ok[s, j]:
                continue
            marg = e_lv[j] * ktu[s, j]
            target = e_cols[j] * scale
            lv[s, j] -= shift / reg
            err = abs(marg - target) / max(target, floor_b[s])
            if err > worst or err != err:
                worst = err
            biggest = max(biggest, abs(lv[s, j]))
        for i in range(n):
            biggest = max(biggest, abs(lu[s, i]))
        col_err[s] = worst
    return biggest


@numba.njit(cache=True, nogil=True, inline="always")
def _exponents(log_x, pot, lscale, ok, reg, inv, out):
    # out_i = log_x_i - (pot_i + reg lscale_i) inv - top over the ok entries (-inf elsewhere),
    # top = their largest (returned; -inf if there are none).
    top = -np.inf
    for i in range(log_x.shape[0]):
        if ok[i]:
            top = max(top, log_x[i] - (pot[i] + reg * lscale[i]) * inv)
    for i in range(log_x.shape[0]):
        out[i] = log_x[i] - (pot[i] + reg * lscale[i]) * inv - top if ok[i] else -np.inf
    return top


@numba.njit(cache=True, nogil=True, inline="always")
def _masked_sum(x, ok):
    total = 0.0
    for i in range(x.shape[0]):
        if ok[i]:
            total += x[i]
    return total


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def c_transforms(C, row_ok, col_ok, padded, f, g, r0, r1):
    """Rows r0..r1, one read of the cost: its finiteness and the c-transforms.

    Writes f (rows r0..r1) = min_j C_ij over the real columns (0 on padding) and lowers g (S, m)
    to min_i (C_ij - f_i) over these real rows (the caller fills g with +inf first). Returns
    whether every entry, padding included, is finite.

    Rows go in blocks of ``_BLOCK`` (as in :func:`sweep`): the block's minima, then one pass
    that lowers each column by the block's four differences, so the column minima are read and
    written once per block instead of once per row (measured, one thread, 1024 x 1024: 1.0 ->
    0.55-0.66 ms; the minima are exact, so the numbers are the same).
    """
    S, _, m = C.shape
    big = np.finfo(C.dtype).max
    nonfinite = C.dtype.type(0.0)
    lanes = np.empty(_LANES, C.dtype)
    lows = np.empty(_BLOCK, C.dtype)
    for s in range(S):
        gs = g[s]
        for i0 in range(r0, r1, _BLOCK):
            nb = min(_BLOCK, r1 - i0)
            whole = nb == _BLOCK
            for b in range(nb):
                row = C[s, i0 + b]
                # x * 0 is 0 for finite x and NaN otherwise: a check that vectorises.
                for j in range(m):
                    nonfinite += row[j] * 0.0
                lows[b] = _row_min(row, col_ok[s], padded, big, lanes)
                if padded and not row_ok[s, i0 + b]:
                    f[s, i0 + b] = 0.0
                    whole = False
                else:
                    f[s, i0 + b] = lows[b]
            if whole:
                q0, q1, q2, q3 = C[s, i0], C[s, i0 + 1], C[s, i0 + 2], C[s, i0 + 3]
                l0, l1, l2, l3 = lows[0], lows[1], lows[2], lows[3]
                for j in range(m):
                    x0, x1 = q0[j] - l0, q1[j] - l1
                    x2, x3 = q2[j] - l2, q3[j] - l3
                    x0 = x0 if x0 < x1 else x1
                    x2 = x2 if x2 < x3 else x3
                    x0 = x0 if x0 < x2 else x2
                    gs[j] = x0 if x0 < gs[j] else gs[j]
            else:
                for b in range(nb):
                    if padded and not row_ok[s, i0 + b]:
                        continue
                    row, low = C[s, i0 + b], lows[b]
                    for j in range(m):
                        x = row[j] - low
                        gs[j] = x if x < gs[j] else gs[j]
    return nonfinite == 0.0


# A row's minimum is taken in this many independent lanes, then across them: a single running
# minimum is a chain of dependent compares that LLVM does not vectorise (measured at 1024 x 1024:
# 1.09 ms a pass against 0.30 ms in 16 lanes). The minimum is exact, so it is the same number.
_LANES = 16


@numba.njit(cache=True, nogil=True, fastmath=_FAST, inline="always")
def _row_min(row, ok, padded, big, lanes):
    # min_j row[j] over the real columns (ok; all of them unless padded), big if there are none.
    m = row.shape[0]
    L = lanes.shape[0]
    lanes[:] = big
    full = m - m % L
    if padded:
        for j0 in range(0, full, L):
            for k in range(L):
                x = row[j0 + k] if ok[j0 + k] else big
                lanes[k] = x if x < lanes[k] else lanes[k]
    else:
        for j0 in range(0, full, L):
            for k in range(L):
                x = row[j0 + k]
                lanes[k] = x if x < lanes[k] else lanes[k]
    low = big
    for k in range(L):
        low = lanes[k] if lanes[k] < low else low
    for j in range(full, m):
        if (not padded or ok[j]) and row[j] < low:
            low = row[j]
    return low


# exp in float32 as a vectorisable loop (the kernel's build and the column steps): numba calls
# libm's expf one element at a time (no SVML here), and torch's sub, add and exp_ took 0.86 ms to
# build a 1024 x 1024 kernel where the compiled pass takes 0.49 (one thread). Cody-Waite
# reduction x = k ln2 + r, |r| <= ln2 / 2, Cephes' expf polynomial, 2^k from its exponent bits
# (as 2 * 2^(k-1), so that k = 128 still has a normal 2^(k-1)): within 2 ulp of libm
# (tests/train/test_ot.py).
_LOG2E = 1.44269504088896341
_LN2_HI = 0.693359375
_LN2_LO = -2.12194440e-4
_ROUND = 12582912.0  # 1.5 * 2^23: x + _ROUND - _ROUND rounds x to an integer (|x| < 2^22)
_EXP_LOW = -86.0  # at or below: 0 (exp(-86) = 4.4e-38, near float32's smallest normal)
_EXP_HIGH = 88.8  # above exp's float32 range (88.72): inf


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def vexp32(x, out, bits):
    """Element-wise ``out = exp(x)`` of float32 arrays (distinct), in vector registers.

    ``bits`` is int32 scratch at least as long. No reassociation here: the rounding to an integer
    is written as an addition and a subtraction that reassociation would fold away.
    """
    low, high = np.float32(_EXP_LOW), np.float32(_EXP_HIGH)
    scale = bits.view(np.float32)
    for j in range(x.shape[0]):
        v = min(max(x[j], low), high)
        k = (v * np.float32(_LOG2E) + np.float32(_ROUND)) - np.float32(_ROUND)
        r = (v - k * np.float32(_LN2_HI)) - k * np.float32(_LN2_LO)
        p = np.float32(1.9875691500e-4)
        p = p * r + np.float32(1.3981999507e-3)
        p = p * r + np.float32(8.3334519073e-3)
        p = p * r + np.float32(4.1665795894e-2)
        p = p * r + np.float32(1.6666665459e-1)
        p = p * r + np.float32(5.0000001201e-1)
        y = ((p * r) * r + r + np.float32(1.0)) * np.float32(2.0)
        out[j] = y if v > low else np.float32(0.0)
        bits[j] = (np.int32(k) + 126) << 23
    for j in range(x.shape[0]):
        out[j] *= scale[j]


@numba.njit(cache=True, nogil=True)
def vexp_libm(x, out, bits):
    """Element-wise ``out = exp(x)`` with libm, one element at a time (float64)."""
    for j in range(x.shape[0]):
        out[j] = math.exp(x[j])


def vexp(x, out, bits):
    """Element-wise ``out = exp(x)``: :func:`vexp32` for float32 arrays, else :func:`vexp_libm`."""
    np.exp(x, out=out)


@overload(vexp)
def _vexp_by_dtype(x, out, bits):
    # Chosen when a kernel is compiled, from the arrays' type.
    if x.dtype == numba.float32:
        return lambda x, out, bits: vexp32(x, out, bits)
    return lambda x, out, bits: vexp_libm(x, out, bits)


@numba.njit(cache=True, nogil=True)
def build_kernel(K, C, f, g, inv_reg, row_ok, col_ok, padded, r0, r1):
    """Rows r0..r1, in place: K_ij = exp((f_i + g_j - C_ij) / reg), 0 on padding; float32."""
    S, _, m = C.shape
    x = np.empty(m, np.float32)
    bits = np.empty(m, np.int32)
    for s in range(S):
        for i in range(r0, r1):
            out = K[s, i]
            if padded and not row_ok[s, i]:
                out[:] = 0.0
                continue
            row, fi, gs = C[s, i], f[s, i], g[s]
            for j in range(m):
                x[j] = (fi + gs[j] - row[j]) * inv_reg
            vexp32(x, out, bits)
            if padded:
                ok = col_ok[s]
                for j in range(m):
                    if not ok[j]:
                        out[j] = 0.0


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def scale_plan(K, lu, lv, r0, r1):
    """In place, rows r0..r1: K_ij *= exp(lu_i) exp(lv_j), the plan; whether it is finite."""
    S, _, m = K.shape
    nonfinite = K.dtype.type(0.0)
    for s in range(S):
        ev = np.exp(lv[s])
        for i in range(r0, r1):
            eu = K.dtype.type(math.exp(lu[s, i]))
            row = K[s, i]
            for j in range(m):
                row[j] *= eu * ev[j]
                nonfinite += row[j] * 0.0
    return nonfinite == 0.0


# --- the whole iteration, compiled -------------------------------------------------------------

# The over-relaxation factor's state (see ot._Relaxation): a float64 array of these entries.
(RELAX_OMEGA, RELAX_BEST, RELAX_SAFE, RELAX_AUTO, RELAX_WINDOW, RELAX_CAP, RELAX_COUNT,
 RELAX_FIRST) = range(8)  # fmt: skip
RELAX_STATE = 8  # its length


@numba.njit(cache=True, nogil=True)
def relax_update(state, history, err, tol):
    """One step of ``ot._Relaxation``: record err, return the factor for the next iteration."""
    k = int(state[RELAX_COUNT])
    history[k] = err
    k += 1
    state[RELAX_COUNT] = k
    if err < state[RELAX_BEST]:
        state[RELAX_BEST] = err
    omega = state[RELAX_OMEGA]
    if err > 10.0 * state[RELAX_BEST] and omega != 1.0:
        state[RELAX_OMEGA], state[RELAX_SAFE] = 1.0, 1.0
        return 1.0
    window, first = int(state[RELAX_WINDOW]), int(state[RELAX_FIRST])
    if state[RELAX_AUTO] == 0.0 or state[RELAX_SAFE] != 0.0 or k < first:
        return omega
    # The first estimate after `first` iterations (over the steps since the second: the first
    # error is measured before any column step), then one every `window`.
    span = min(window, k - 2) if k == first else window
    if k != first and (k - first) % window:
        return omega
    if err < 100.0 * tol:
        return omega  # near the float floor the decay is noise, keep what works
    old = history[k - 1 - span]
    if not (0.0 < err < old):
        return omega
    r = (err / old) ** (1.0 / span)
    if r <= omega - 1.0 + 0.02:
        return omega  # already at (or past) the optimum: the rate is omega - 1
    q = min(max(((r + omega - 1.0) / omega) ** 2 / r, 0.0), 0.9999)
    omega = min(state[RELAX_CAP], max(omega, 2.0 / (1.0 + math.sqrt(1.0 - q))))
    state[RELAX_OMEGA] = omega
    return omega


@numba.njit(cache=True, nogil=True)
def _absorb(K, C, f, g, lu, lv, reg, row_ok, col_ok, padded):
    # The scalings into the potentials, and the kernel rebuilt from them (float32).
    f += reg * lu
    g += reg * lv
    lu[:] = 0.0
    lv[:] = 0.0
    build_kernel(K, C, f, g, np.float32(1.0 / reg), row_ok, col_ok, padded, 0, K.shape[1])


@numba.njit(cache=True, nogil=True)
def solve_serial(
    K, C, f, g, lu, lv, ktu, row_err, col_err, err, log_a, log_b, a, b, row_ok, col_ok, padded,
    floor_a, floor_b, reg, inv1, inv2, fi1, fi2, damp1, damp2, translate, tau, tol, max_iter,
    relax, history,
):  # fmt: skip
    """The iterations of ``ot._solve_fused`` on one thread, float32: (iterations, absorptions).

    The same steps as its loop over the threaded kernels, in one compiled call (at 1024 x 1024 a
    sweep takes about 0.15 ms, and the Python between two sweeps cost a fifth of that). Updates
    f, g, lu, lv, K, err (S,) and the relaxation state in place; the kernel is absorbed once
    already (built from f and g).
    """
    S, n, _ = K.shape
    saved = np.empty_like(lu)
    absorptions, iterations = 1, 0
    w = relax[RELAX_OMEGA]
    for it in range(1, max_iter + 1):
        iterations = it
        saved[:] = lu
        if not sweep(K, lu, lv, f, log_a, a, row_ok, floor_a, reg, inv1, fi1, damp1, w, True, 0, n,
                     ktu, row_err):  # fmt: skip
            # A row's mass underflowed: absorb and sweep again (rare: entries <= 1).
            lu[:] = saved
            _absorb(K, C, f, g, lu, lv, reg, row_ok, col_ok, padded)
            absorptions += 1
            saved[:] = lu
            sweep(K, lu, lv, f, log_a, a, row_ok, floor_a, reg, inv1, fi1, damp1, w, False, 0, n,
                  ktu, row_err)  # fmt: skip
        worst = 0.0
        for s in range(S):
            e = row_err[s] if row_err[s] > col_err[s] or row_err[s] != row_err[s] else col_err[s]
            err[s] = e
            if e > worst or e != e:
                worst = e
        if worst < tol:
            lu[:] = saved  # the state the error was measured on
            iterations = it - 1
            break
        biggest = finish(ktu, lu, lv, f, g, log_a, log_b, b, row_ok, col_ok, floor_b, reg, inv1,
                         inv2, fi2, damp2, w, translate, True, col_err)  # fmt: skip
        if biggest < 0:
            # A column's mass underflowed: absorb and recompute the sums.
            _absorb(K, C, f, g, lu, lv, reg, row_ok, col_ok, padded)
            absorptions += 1
            column_sums(K, lu, row_ok, ktu)
            biggest = finish(ktu, lu, lv, f, g, log_a, log_b, b, row_ok, col_ok, floor_b, reg,
                             inv1, inv2, fi2, damp2, w, translate, False, col_err)  # fmt: skip
        if biggest > tau:
            _absorb(K, C, f, g, lu, lv, reg, row_ok, col_ok, padded)
            absorptions += 1
        w = relax_update(relax, history, worst, tol)
    return iterations, absorptions


# --- rows split between threads ------------------------------------------------------------------

# From this many matrix entries on (8 MB in float32) the rows are split between threads. Measured
# (whole solves, two threads against one, taken in turn on a 2-core machine): 26 against 36 ms at
# 2048 x 2048, 38 against 53 ms for four 1024 x 1024 problems (MS-FSOT's scales), 121 against
# 162 ms at 4096 x 4096. Below it a sweep takes 0.13-0.2 ms (1024 x 1024), one thread.
PARALLEL_ENTRIES = 1 << 21

_POOL: ThreadPoolExecutor | None = None
_POOL_PID = 0


def _pool(threads: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_PID
    if _POOL is None or _POOL_PID != os.getpid() or _POOL._max_workers < threads:
        _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="sinkhorn")
        _POOL_PID = os.getpid()
    return _POOL


def row_chunks(K: np.ndarray, threads: int) -> list[tuple[int, int]]:
    """Row ranges, one per thread: a single one for small matrices."""
    n = K.shape[1]
    if threads <= 1 or K.size < PARALLEL_ENTRIES or n < 2 * threads:
        return [(0, n)]
    edges = np.linspace(0, n, threads + 1).astype(int)
    return [(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]


def parallel_sweep(chunks, args, w, strict, ktu, row_err) -> bool:
    """:func:`sweep` over the row chunks, concurrently; sums their column sums into ktu.

    ``args`` are sweep's K, lu, lv, f, log_a, a, row_ok, floor_a, reg, inv1, fi1, damp1.
    """
    if len(chunks) == 1:
        return sweep(*args, w, strict, *chunks[0], ktu, row_err)
    parts = [(np.empty_like(ktu), np.empty_like(row_err)) for _ in chunks]
    jobs = [
        _pool(len(chunks)).submit(sweep, *args, w, strict, r0, r1, acc, err)
        for (r0, r1), (acc, err) in zip(chunks, parts, strict=True)
    ]
    ok = all([job.result() for job in jobs])
    np.sum([acc for acc, _ in parts], axis=0, out=ktu)
    np.max([err for _, err in parts], axis=0, out=row_err)
    return ok


def _on_chunks(kernel, chunks, *args) -> list:
    """``kernel(*args, r0, r1)`` for every row chunk, concurrently when there are several."""
    if len(chunks) == 1:
        return [kernel(*args, *chunks[0])]
    jobs = [_pool(len(chunks)).submit(kernel, *args, r0, r1) for r0, r1 in chunks]
    return [job.result() for job in jobs]


def parallel_scale_plan(chunks, K, lu, lv) -> bool:
    """:func:`scale_plan` over the row chunks, concurrently; whether the plan is finite."""
    return all(_on_chunks(scale_plan, chunks, K, lu, lv))


def parallel_build_kernel(chunks, C, f, g, reg, row_ok, col_ok, padded, K) -> None:
    """:func:`build_kernel` over the row chunks, concurrently (float32)."""
    _on_chunks(build_kernel, chunks, K, C, f, g, np.float32(1.0 / reg), row_ok, col_ok, padded)


def parallel_c_transforms(chunks, C, row_ok, col_ok, padded) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`c_transforms` over the row chunks, concurrently: (f, g, whether C is finite)."""
    S, n, m = C.shape
    f = np.zeros((S, n), C.dtype)
    parts = [np.full((S, m), np.inf, C.dtype) for _ in chunks]
    args = (C, row_ok, col_ok, padded, f)
    if len(chunks) == 1:
        finite = c_transforms(*args, parts[0], *chunks[0])
    else:
        jobs = [
            _pool(len(chunks)).submit(c_transforms, *args, part, r0, r1)
            for part, (r0, r1) in zip(parts, chunks, strict=True)
        ]
        finite = all([job.result() for job in jobs])
    g = np.min(parts, axis=0) if len(parts) > 1 else parts[0]
    g[~col_ok] = 0.0
    return f, g, finite
