"""Numba kernels of the virtual-scan pipeline: the loops over points, and nothing else.

Every kernel is ``@njit(cache=True, nogil=True)`` and deterministic: the result depends only on
the inputs and their order (sums are accumulated in input order), so a killed and resumed run
reproduces an uninterrupted one bit for bit.
"""

from __future__ import annotations

import numba
import numpy as np

# --- voxel keys ----------------------------------------------------------------------------------

# A voxel index (ix, iy, iz) packs into one int64: 21 bits per axis after adding _BIAS, so
# |index| < 2**20 (about +-100 km at 10 cm voxels).
VOXEL_BITS = 21
VOXEL_BIAS = 1 << (VOXEL_BITS - 1)
_MASK21 = (1 << VOXEL_BITS) - 1
EMPTY = np.int64(-1)


@numba.njit(cache=True, nogil=True)
def pack_voxels(ijk):
    """(N, 3) int64 voxel indices -> (N,) int64 keys (see VOXEL_BITS)."""
    n = ijk.shape[0]
    out = np.empty(n, np.int64)
    for i in range(n):
        out[i] = (
            ((ijk[i, 0] + VOXEL_BIAS) << (2 * VOXEL_BITS))
            | ((ijk[i, 1] + VOXEL_BIAS) << VOXEL_BITS)
            | (ijk[i, 2] + VOXEL_BIAS)
        )
    return out


@numba.njit(cache=True, nogil=True)
def unpack_voxels(keys):
    """(N,) int64 keys -> (N, 3) int64 voxel indices."""
    n = keys.shape[0]
    out = np.empty((n, 3), np.int64)
    for i in range(n):
        k = keys[i]
        out[i, 0] = ((k >> (2 * VOXEL_BITS)) & _MASK21) - VOXEL_BIAS
        out[i, 1] = ((k >> VOXEL_BITS) & _MASK21) - VOXEL_BIAS
        out[i, 2] = (k & _MASK21) - VOXEL_BIAS
    return out


# --- open-addressing accumulator keyed by (voxel, panoptic id) -----------------------------------


@numba.njit(cache=True, nogil=True)
def _slot(kv, kp, mask):
    # Fibonacci hashing of both keys; uint64 arithmetic wraps, which is what we want.
    h = np.uint64(kv) * np.uint64(0x9E3779B97F4A7C15)
    h ^= np.uint64(kp) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= h >> np.uint64(29)
    return np.int64(h & np.uint64(mask))


@numba.njit(cache=True, nogil=True)
def _find_or_insert(tkv, tkp, a, b, mask, n_used):
    # Open addressing with linear probing: the slot holding key (a, b), claimed if new.
    h = _slot(a, b, mask)
    while True:
        if tkv[h] == -1:
            tkv[h] = a
            tkp[h] = b
            return h, n_used + 1
        if tkv[h] == a and tkp[h] == b:
            return h, n_used
        h = (h + 1) & mask


@numba.njit(cache=True, nogil=True)
def hash_accumulate(tkv, tkp, tcount, tsum, n_used, kv, kp, values):
    """Add points into a hash table of (voxel, panoptic) entries.

    The table must have room: capacity (a power of two) >= 2 * (n_used + len(kv)).

    Args:
        tkv, tkp: (C,) int64 table keys (voxel key, panoptic id); tkv == -1 marks a free slot.
        tcount: (C,) uint32 points per entry.
        tsum: (C, F) float64 per-entry sums of ``values``.
        n_used: entries in use.
        kv, kp: (N,) int64 keys of the points.
        values: (N, F) float32 values to sum.

    Returns:
        The new number of entries in use.
    """
    mask = tkv.shape[0] - 1
    F = values.shape[1]
    for i in range(kv.shape[0]):
        a = kv[i]
        b = kp[i]
        h, n_used = _find_or_insert(tkv, tkp, a, b, mask, n_used)
        tcount[h] += 1
        for f in range(F):
            tsum[h, f] += values[i, f]
    return n_used


@numba.njit(cache=True, nogil=True)
def hash_merge(tkv, tkp, tcount, tsum, n_used, kv, kp, count, sums):
    """Add whole entries (e.g. of another table) into a hash table; see ``hash_accumulate``."""
    mask = tkv.shape[0] - 1
    F = sums.shape[1]
    for i in range(kv.shape[0]):
        a = kv[i]
        b = kp[i]
        h, n_used = _find_or_insert(tkv, tkp, a, b, mask, n_used)
        tcount[h] += count[i]
        for f in range(F):
            tsum[h, f] += sums[i, f]
    return n_used


# --- per-group reductions over sorted runs -------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def reduce_voxel_runs(kv, kp, count, sums):
    """Reduce entries sorted by voxel key into voxels; the label is the majority panoptic id.

    Args:
        kv: (E,) int64 voxel keys, sorted ascending (entries of one voxel are contiguous).
        kp: (E,) int64 panoptic ids.
        count: (E,) uint32 points per entry.
        sums: (E, F) float64 value sums per entry.

    Returns:
        keys (V,) int64, panoptic (V,) int64 (the id with most points; ties: the smaller id),
        count (V,) uint32, sums (V, F) float64.
    """
    E = kv.shape[0]
    F = sums.shape[1]
    n = 0
    for i in range(E):
        if i == 0 or kv[i] != kv[i - 1]:
            n += 1
    keys = np.empty(n, np.int64)
    pan = np.empty(n, np.int64)
    cnt = np.zeros(n, np.uint32)
    out = np.zeros((n, F), np.float64)
    best = np.zeros(n, np.uint32)
    j = -1
    for i in range(E):
        if i == 0 or kv[i] != kv[i - 1]:
            j += 1
            keys[j] = kv[i]
            pan[j] = kp[i]
            best[j] = count[i]
        elif count[i] > best[j] or (count[i] == best[j] and kp[i] < pan[j]):
            pan[j] = kp[i]
            best[j] = count[i]
        cnt[j] += count[i]
        for f in range(F):
            out[j, f] += sums[i, f]
    return keys, pan, cnt, out


# --- inverse-distance weighting ------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def idw(dist, index, values, n_source, eps, fallback):
    """Inverse-distance weighted mean of k neighbours per query.

    Args:
        dist: (Q, k) float64 neighbour distances (inf for a missing neighbour, as cKDTree gives).
        index: (Q, k) int64 neighbour indices (n_source for a missing neighbour).
        values: (n_source,) float32 source values.
        n_source: number of source values.
        eps: added to each distance so an exact hit does not divide by zero.
        fallback: (Q,) float32 value where a query has no neighbour.

    Returns:
        (Q,) float32.
    """
    Q, k = dist.shape
    out = np.empty(Q, np.float32)
    for q in range(Q):
        wsum = 0.0
        vsum = 0.0
        for j in range(k):
            i = index[q, j]
            if i < n_source:
                w = 1.0 / (dist[q, j] + eps)
                wsum += w
                vsum += w * values[i]
        out[q] = vsum / wsum if wsum > 0.0 else fallback[q]
    return out


# --- mesh triangles ------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _distance(points, i, j):
    dx = points[i, 0] - points[j, 0]
    dy = points[i, 1] - points[j, 1]
    dz = points[i, 2] - points[j, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@numba.njit(cache=True, nogil=True)
def keep_triangles(points, r, tri, gap_m, gap_ratio, edge_m, edge_per_m):
    """(T,) bool: triangles that bridge no depth gap and have no over-long edge.

    A triangle is dropped when its vertex ranges ``r`` differ by more than
    ``max(gap_m, gap_ratio * rmin)`` or an edge is longer than ``edge_m + edge_per_m * rmin``
    (``rmin``: its nearest vertex's range).
    """
    T = tri.shape[0]
    keep = np.empty(T, np.bool_)
    for t in range(T):
        a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
        rmin = min(r[a], r[b], r[c])
        rmax = max(r[a], r[b], r[c])
        ok = rmax - rmin <= max(gap_m, gap_ratio * rmin)
        if ok:
            limit = edge_m + edge_per_m * rmin
            ok = (
                _distance(points, a, b) <= limit
                and _distance(points, b, c) <= limit
                and _distance(points, c, a) <= limit
            )
        keep[t] = ok
    return keep


# --- k nearest neighbours through a range image -------------------------------------------------


@numba.njit(cache=True, nogil=True)
def bucket_by_cell(row, col, W, n_cells):
    """Points grouped by pixel: a stable counting sort (what argsort + searchsorted give, O(N)).

    Args:
        row, col: (N,) integer pixel of each point.
        W: image width (cell = row * W + col).
        n_cells: H * W; points of cells outside [0, n_cells) are left out.

    Returns:
        order (M,) int64, the points cell by cell and in input order within a cell, and
        cell_start (n_cells + 1,) int64, CSR offsets into ``order``.
    """
    n = row.shape[0]
    cell_start = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        c = np.int64(row[i]) * W + np.int64(col[i])
        if 0 <= c < n_cells:
            cell_start[c + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    order = np.empty(cell_start[n_cells], np.int64)
    for i in range(n):
        c = np.int64(row[i]) * W + np.int64(col[i])
        if 0 <= c < n_cells:
            order[fill[c]] = i
            fill[c] += 1
    return order, cell_start


@numba.njit(cache=True, nogil=True)
def image_knn_idw(
    q_row, q_col, q_xyz, cell_start, src_xyz, src_val, H, W, dr, dc, k, max_d, eps, fallback
):
    """Inverse-distance mean over the k nearest source points found near each query's pixel.

    The source points are bucketed by pixel of their own sensor's image (``cell_start``: CSR
    offsets over the H*W cells, points sorted by cell). A query looks at the cells within
    ``dr`` rows and ``dc`` columns (columns wrap around) of its pixel: where the query lies near
    the source sensor's viewpoint (a virtual scan at the source pose), its nearest neighbours
    are in those cells.

    Args:
        q_row, q_col: (Q,) int64 pixel of each query in the source image (row -1: none).
        q_xyz: (Q, 3) float32 queries, source sensor frame.
        cell_start: (H*W + 1,) int64.
        src_xyz: (N, 3) float32 source points sorted by cell.
        src_val: (N,) float32 their values.
        H, W: image size.
        dr, dc: window half-size.
        k: neighbours.
        max_d: neighbours farther than this are ignored.
        eps: added to distances.
        fallback: (Q,) float32 value where no neighbour is within max_d.

    Returns:
        (Q,) float32.
    """
    Q = q_row.shape[0]
    out = np.empty(Q, np.float32)
    best_d = np.empty(k, np.float64)
    best_v = np.empty(k, np.float64)
    max_d2 = max_d * max_d
    for q in range(Q):
        for j in range(k):
            best_d[j] = np.inf
            best_v[j] = 0.0
        r0 = q_row[q]
        if r0 >= 0:
            qx = q_xyz[q, 0]
            qy = q_xyz[q, 1]
            qz = q_xyz[q, 2]
            for r in range(max(r0 - dr, 0), min(r0 + dr, H - 1) + 1):
                for d in range(-dc, dc + 1):
                    c = (q_col[q] + d) % W
                    cell = r * W + c
                    for i in range(cell_start[cell], cell_start[cell + 1]):
                        ex = src_xyz[i, 0] - qx
                        ey = src_xyz[i, 1] - qy
                        ez = src_xyz[i, 2] - qz
                        d2 = ex * ex + ey * ey + ez * ez
                        if d2 > max_d2 or d2 >= best_d[k - 1]:
                            continue
                        # Insert into the sorted best-k list.
                        j = k - 1
                        while j > 0 and best_d[j - 1] > d2:
                            best_d[j] = best_d[j - 1]
                            best_v[j] = best_v[j - 1]
                            j -= 1
                        best_d[j] = d2
                        best_v[j] = src_val[i]
        wsum = 0.0
        vsum = 0.0
        for j in range(k):
            if best_d[j] < np.inf:
                w = 1.0 / (np.sqrt(best_d[j]) + eps)
                wsum += w
                vsum += w * best_v[j]
        out[q] = vsum / wsum if wsum > 0.0 else fallback[q]
    return out


# --- nearest point per pixel ---------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def nearest_per_pixel(rows, cols, ranges, H, W):
    """Index of the closest point in each pixel (-1 where none); ties keep the earlier point."""
    best = np.full((H, W), np.inf, np.float32)
    index = np.full((H, W), -1, np.int64)
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        if r < 0 or c < 0:
            continue
        if ranges[i] < best[r, c]:
            best[r, c] = ranges[i]
            index[r, c] = i
    return index


# --- voxel-neighbourhood normals -----------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def _first_at_or_above(ijk, lo, hi, z):
    """The first j in [lo, hi) with ijk[j, 2] >= z (hi: none); the column is sorted by iz.

    A binary search: a facade's column holds ~100 voxels, and scanning each neighbouring
    column from its bottom to the neighbourhood's was most of ``voxel_normals``' time there.
    The same voxels are then visited in the same order, so every sum is unchanged.
    """
    while lo < hi:
        mid = (lo + hi) >> 1
        if ijk[mid, 2] < z:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True, nogil=True, inline="always")
def _sector8(a, b):
    """``int((arctan2(b, a) + pi) * 4 / pi) % 8``, the 45-degree sector of (a, b), exactly.

    From the signs of a and b and whether |b| < |a| (no arctangent: it was a third of
    ``voxel_normals``). Within 1e-9 (relative) of a sector boundary, where the rounding of the
    arctangent decides, the arctangent itself: the two agree everywhere else, since its error
    (a few ulp, ~1e-15 rad) is far below that margin.
    """
    aa, ab = abs(a), abs(b)
    tol = 1e-9 * max(aa, ab)
    if aa <= tol or ab <= tol or abs(aa - ab) <= tol:
        return int((np.arctan2(b, a) + np.pi) * (4.0 / np.pi)) % 8
    if b < 0.0:
        if a < 0.0:
            return 0 if ab < aa else 1
        return 2 if ab > aa else 3
    if a > 0.0:
        return 4 if ab < aa else 5
    return 6 if ab > aa else 7


@numba.njit(cache=True, nogil=True)
def voxel_normals(ijk, pts, min_neighbours, max_radius, linear_ratio=0.05):
    """PCA normal, neighbour spacing and covering gap of every voxel from the voxels around it.

    For each voxel the neighbourhood is the cube of voxels within ``r`` cells, ``r`` growing
    from 1 to ``max_radius`` until it holds ``min_neighbours`` voxels and is not *linear*
    (sparse, far-away surfaces take wider neighbourhoods; a single scan's ring, a line of voxels
    along the ground, grows until it reaches the next ring). The normal is the eigenvector of
    the smallest eigenvalue of the neighbours' covariance; spacing is the median distance to the
    (up to) 4 nearest neighbours.

    Spacing is the along-ring distance on a single scan's map; what a surfel must bridge is the
    largest gap around the voxel, across the rings. ``gap`` measures it: the neighbours are
    sorted into 8 sectors of 45 degrees around the normal (in the tangent plane) and gap is the
    4th smallest of the sectors' nearest distances. On a dense surface every sector has a
    neighbour one voxel away (gap ~ spacing); between rings b apart, 2 sectors along the ring
    hold near neighbours and the other 6 hold the next ring's (gap ~ b); at a surface's edge
    half the sectors are empty but the other 4 still give the spacing (no overhang). Fewer than
    4 occupied sectors (a lone line of voxels): inf.

    Neighbours are found through a 2D index of voxel columns: the voxels are sorted by
    (ix, iy, iz), so each (ix, iy) column is one run of the arrays, and a (nx, ny) table of run
    offsets finds a neighbouring column in O(1) with no hashing (cache-friendly: 4x faster
    than a hash table of the voxel keys).

    Args:
        ijk: (M, 3) int64 voxel indices, unique and sorted by (ix, iy, iz).
        pts: (M, 3) float64 voxel mean positions.
        min_neighbours: neighbours wanted (the voxel itself included).
        max_radius: largest cube radius in cells.
        linear_ratio: a neighbourhood whose middle covariance eigenvalue is below this share of
            the largest is linear (its smallest eigenvector says nothing about the surface).

    Returns:
        normal (M, 3) float64 (unoriented; +Z where fewer than 3 voxels were found),
        spacing (M,) float64 (inf where the voxel has no neighbour), count (M,) int64,
        gap (M,) float64 (inf: fewer than 4 sectors hold a neighbour), linear (M,) bool
        (fewer than 3 neighbours, or a linear neighbourhood at the largest radius).
    """
    m = ijk.shape[0]
    normal = np.zeros((m, 3), np.float64)
    spacing = np.full(m, np.inf, np.float64)
    gap = np.full(m, np.inf, np.float64)
    count = np.zeros(m, np.int64)
    linear = np.zeros(m, np.bool_)
    if m == 0:
        return normal, spacing, count, gap, linear
    x0 = ijk[:, 0].min()
    y0 = ijk[:, 1].min()
    nx = ijk[:, 0].max() - x0 + 1
    ny = ijk[:, 1].max() - y0 + 1
    # Column runs: start[x, y] .. stop[x, y] in the sorted arrays.
    start = np.zeros((nx, ny), np.int64)
    stop = np.zeros((nx, ny), np.int64)
    for i in range(m):
        cx = ijk[i, 0] - x0
        cy = ijk[i, 1] - y0
        if i == 0 or ijk[i, 0] != ijk[i - 1, 0] or ijk[i, 1] != ijk[i - 1, 1]:
            start[cx, cy] = i
        stop[cx, cy] = i + 1
    cov = np.empty((3, 3), np.float64)
    near = np.empty(4, np.float64)
    sector = np.empty(8, np.float64)
    lam = np.empty(3, np.float64)
    # The last radius's neighbours (offset from voxel i, distance) for the sector pass: at most
    # one voxel per cell of the cube.
    nb = np.empty(((2 * max_radius + 1) ** 3, 4), np.float64)
    for i in range(m):
        ix = ijk[i, 0] - x0
        iy = ijk[i, 1] - y0
        iz = ijk[i, 2]
        n = 0
        n_nb = 0
        is_linear = True
        for r in range(1, max_radius + 1):
            n = 0
            n_nb = 0
            sx = sy = sz = 0.0
            sxx = sxy = sxz = syy = syz = szz = 0.0
            for k in range(4):
                near[k] = np.inf
            for cx in range(max(ix - r, 0), min(ix + r, nx - 1) + 1):
                for cy in range(max(iy - r, 0), min(iy + r, ny - 1) + 1):
                    j0 = _first_at_or_above(ijk, start[cx, cy], stop[cx, cy], iz - r)
                    for j in range(j0, stop[cx, cy]):
                        dzc = ijk[j, 2] - iz
                        if dzc < -r:
                            continue
                        if dzc > r:
                            break  # the column is sorted by iz
                        # Centre on voxel i: small numbers, no cancellation in the covariance.
                        x = pts[j, 0] - pts[i, 0]
                        y = pts[j, 1] - pts[i, 1]
                        z = pts[j, 2] - pts[i, 2]
                        n += 1
                        sx += x
                        sy += y
                        sz += z
                        sxx += x * x
                        sxy += x * y
                        sxz += x * z
                        syy += y * y
                        syz += y * z
                        szz += z * z
                        if j != i:
                            d = np.sqrt(x * x + y * y + z * z)
                            nb[n_nb, 0] = x
                            nb[n_nb, 1] = y
                            nb[n_nb, 2] = z
                            nb[n_nb, 3] = d
                            n_nb += 1
                            # Keep the 4 smallest distances (insertion into a sorted array).
                            if d < near[3]:
                                k = 3
                                while k > 0 and near[k - 1] > d:
                                    near[k] = near[k - 1]
                                    k -= 1
                                near[k] = d
            if n >= 3:
                mx, my, mz = sx / n, sy / n, sz / n
                cov[0, 0] = sxx / n - mx * mx
                cov[0, 1] = cov[1, 0] = sxy / n - mx * my
                cov[0, 2] = cov[2, 0] = sxz / n - mx * mz
                cov[1, 1] = syy / n - my * my
                cov[1, 2] = cov[2, 1] = syz / n - my * mz
                cov[2, 2] = szz / n - mz * mz
                _eigenvalues(cov, lam)
                is_linear = lam[1] < linear_ratio * lam[2]
            if n >= min_neighbours and not is_linear:
                break
        count[i] = n
        found = 0
        for k in range(4):
            if near[k] < np.inf:
                found += 1
        if found > 0:
            if found % 2 == 1:
                spacing[i] = near[found // 2]
            else:
                spacing[i] = 0.5 * (near[found // 2 - 1] + near[found // 2])
        if n < 3:
            normal[i, 2] = 1.0
            linear[i] = True
            continue
        linear[i] = is_linear
        _smallest_eigenvector(cov, normal[i])
        if is_linear:
            continue  # no tangent plane to sort neighbours in: gap stays inf
        # Sectors around the normal, over the final neighbourhood (the last radius's voxels).
        nxv, nyv, nzv = normal[i, 0], normal[i, 1], normal[i, 2]
        if abs(nxv) < 0.9:
            hx, hy, hz = 1.0, 0.0, 0.0
        else:
            hx, hy, hz = 0.0, 1.0, 0.0
        ux, uy, uz = nyv * hz - nzv * hy, nzv * hx - nxv * hz, nxv * hy - nyv * hx
        un = np.sqrt(ux * ux + uy * uy + uz * uz)
        ux, uy, uz = ux / un, uy / un, uz / un
        wx, wy, wz = nyv * uz - nzv * uy, nzv * ux - nxv * uz, nxv * uy - nyv * ux
        for k in range(8):
            sector[k] = np.inf
        for q in range(n_nb):
            x, y, z, d = nb[q, 0], nb[q, 1], nb[q, 2], nb[q, 3]
            k = _sector8(x * ux + y * uy + z * uz, x * wx + y * wy + z * wz)
            if d < sector[k]:
                sector[k] = d
        sector.sort()
        gap[i] = sector[3]
    return normal, spacing, count, gap, linear


@numba.njit(cache=True, nogil=True)
def _trigonometric(a):
    # (q, p, phi) of a symmetric 3x3 matrix: its eigenvalues are q + 2 p cos(phi + 2 pi k / 3),
    # k = 0 the largest and k = 1 the smallest; phi is 0 when p is 0 (a multiple of I).
    p1 = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
    q = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    p2 = (a[0, 0] - q) ** 2 + (a[1, 1] - q) ** 2 + (a[2, 2] - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    if p < 1e-15:
        return q, p, 0.0
    b00 = (a[0, 0] - q) / p
    b11 = (a[1, 1] - q) / p
    b22 = (a[2, 2] - q) / p
    b01 = a[0, 1] / p
    b02 = a[0, 2] / p
    b12 = a[1, 2] / p
    det = (
        b00 * (b11 * b22 - b12 * b12)
        - b01 * (b01 * b22 - b12 * b02)
        + b02 * (b01 * b12 - b11 * b02)
    )
    r = min(max(det / 2.0, -1.0), 1.0)
    return q, p, np.arccos(r) / 3.0


@numba.njit(cache=True, nogil=True)
def _eigenvalues(a, out):
    # Eigenvalues of a symmetric 3x3 matrix, ascending (the trigonometric closed form).
    q, p, phi = _trigonometric(a)
    if p < 1e-15:
        out[0] = out[1] = out[2] = q
        return
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    out[0] = lo
    out[1] = 3.0 * q - hi - lo
    out[2] = hi


@numba.njit(cache=True, nogil=True)
def _smallest_eigenvector(a, out):
    # Closed form for a symmetric 3x3 matrix (trigonometric eigenvalues, then the eigenvector as
    # the longest cross product of two rows of A - lambda I): ~20x faster than LAPACK per call.
    q, p, phi = _trigonometric(a)
    out[0] = 0.0
    out[1] = 0.0
    out[2] = 1.0
    if p < 1e-12:
        return  # isotropic: every direction is an eigenvector
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    r0x, r0y, r0z = a[0, 0] - lam, a[0, 1], a[0, 2]
    r1x, r1y, r1z = a[0, 1], a[1, 1] - lam, a[1, 2]
    r2x, r2y, r2z = a[0, 2], a[1, 2], a[2, 2] - lam
    best = -1.0
    for k in range(3):
        if k == 0:
            cx, cy, cz = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
        elif k == 1:
            cx, cy, cz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
        else:
            cx, cy, cz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
        n2 = cx * cx + cy * cy + cz * cz
        if n2 > best:
            best = n2
            out[0], out[1], out[2] = cx, cy, cz
    if best <= 1e-300:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 1.0
        return
    s = 1.0 / np.sqrt(best)
    out[0] *= s
    out[1] *= s
    out[2] *= s


# --- rigid transforms ----------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def transform_f64(T, pts):
    """(N, 3) float64 points ``T @ p``.

    A loop instead of BLAS, which for (N, 3) @ (3, 3) spends more time waking threads than
    multiplying (and is noisy on a shared machine).
    """
    n = pts.shape[0]
    out = np.empty((n, 3), np.float64)
    for i in range(n):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        for k in range(3):
            out[i, k] = T[k, 0] * x + T[k, 1] * y + T[k, 2] * z + T[k, 3]
    return out


@numba.njit(cache=True, nogil=True)
def rotate_f32(R, dirs):
    """(N, 3) float32 directions ``R @ d``."""
    n = dirs.shape[0]
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        x = dirs[i, 0]
        y = dirs[i, 1]
        z = dirs[i, 2]
        for k in range(3):
            out[i, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * z
    return out


# --- map: points -> voxel records grouped by tile ------------------------------------------------


@numba.njit(cache=True, nogil=True)
def voxelize_scan(T, pts, intensity, semantic, instance, voxel_m, vpt, min_r2, max_r2):
    """Voxel records of a scan's points, grouped by map tile (a counting sort, stable).

    Each point within [sqrt(min_r2), sqrt(max_r2)] of its sensor is moved into the map frame
    (float64), and gives a record: its voxel key, its panoptic id (instance << 8 | semantic),
    and the values summed per voxel (offset from the voxel corner x, y, z in metres, intensity).

    Args:
        T: (4, 4) float64 T_map_sensor.
        pts: (N, 3) float32 sensor-frame points.
        intensity: (N,) float32; semantic: (N,) uint8; instance: (N,) uint32.
        voxel_m: voxel edge.
        vpt: voxels per tile edge.
        min_r2, max_r2: squared range limits.

    Returns:
        kv (K,) int64, kp (K,) int64, values (K, 4) float32, ordered by tile (input order
        within a tile); tiles (G, 2) int64; bounds (G + 1,) int64 (tile g owns records
        bounds[g]:bounds[g+1]).
    """
    n = pts.shape[0]
    keep = np.empty(n, np.bool_)
    ijk = np.empty((n, 3), np.int64)
    local = np.empty((n, 3), np.float64)
    # Distinct tiles of this scan (a few dozen): a small linear list is enough.
    tiles = np.empty((256, 2), np.int64)
    counts = np.zeros(256, np.int64)
    slot = np.empty(n, np.int64)
    g = 0
    last = -1
    for i in range(n):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        r2 = x * x + y * y + z * z
        keep[i] = min_r2 <= r2 <= max_r2
        if not keep[i]:
            continue
        for k in range(3):
            p = T[k, 0] * x + T[k, 1] * y + T[k, 2] * z + T[k, 3]
            c = np.int64(np.floor(p / voxel_m))
            ijk[i, k] = c
            local[i, k] = p - c * voxel_m
        a = ijk[i, 0] // vpt
        b = ijk[i, 1] // vpt
        # Consecutive points mostly share a tile (scans are stored beam by beam).
        s = last if last >= 0 and tiles[last, 0] == a and tiles[last, 1] == b else -1
        if s < 0:
            for t in range(g):
                if tiles[t, 0] == a and tiles[t, 1] == b:
                    s = t
                    break
        if s < 0:
            if g == tiles.shape[0]:
                grown = np.empty((2 * g, 2), np.int64)
                grown[:g] = tiles
                tiles = grown
                cgrown = np.zeros(2 * g, np.int64)
                cgrown[:g] = counts
                counts = cgrown
            tiles[g, 0] = a
            tiles[g, 1] = b
            s = g
            g += 1
        last = s
        slot[i] = s
        counts[s] += 1
    bounds = np.zeros(g + 1, np.int64)
    for t in range(g):
        bounds[t + 1] = bounds[t] + counts[t]
    K = bounds[g]
    kv = np.empty(K, np.int64)
    kp = np.empty(K, np.int64)
    values = np.empty((K, 4), np.float32)
    fill = bounds[:g].copy()
    for i in range(n):
        if not keep[i]:
            continue
        j = fill[slot[i]]
        fill[slot[i]] += 1
        kv[j] = (
            ((ijk[i, 0] + VOXEL_BIAS) << (2 * VOXEL_BITS))
            | ((ijk[i, 1] + VOXEL_BIAS) << VOXEL_BITS)
            | (ijk[i, 2] + VOXEL_BIAS)
        )
        kp[j] = (np.int64(instance[i]) << 8) | np.int64(semantic[i])
        values[j, 0] = local[i, 0]
        values[j, 1] = local[i, 1]
        values[j, 2] = local[i, 2]
        values[j, 3] = intensity[i]
    return kv, kp, values, tiles[:g].copy(), bounds
