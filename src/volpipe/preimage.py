"""The numba kernels of the volume SSD (:mod:`volpipe.deform`): pre-images of output voxels and
the rest volume sampled at them.

For every output voxel ``y`` the kernels solve ``M(x) x = y`` by the skinning-aware fixed point
``x <- M(x)^-1 y`` over coarse nodes, then coarse cells, then voxel rows (the algorithm is
described in :mod:`volpipe.deform`, which prepares the arrays and calls :data:`_run_parallel` in
memory and :data:`_run_serial` in one chunked block).  The kernels read the weight, one-hot, rest
and body arrays flat, through the per-axis offset tables of a ``_Layout`` (local voxel (z, y, x)
is element ``z[z] + y[y] + x[x]``), so that one kernel serves a whole volume in C order and the
tile-major arrays of the chunked path.

They live in their own module so that numba's on-disk cache of them (which any edit of their
source file invalidates) survives changes to the Python code around them.
"""

from __future__ import annotations

import math
import types
from typing import Any

import numpy as np
from numba import njit, prange

# one-hot map values: bone b + 1 where a voxel's weights are one-hot of bone b; 0 for voxels in
# tiles of a block's region that were not read (so that an unread tile is a page of zeros that
# is never touched), 255 where the weights are not one-hot
_NOT_LOADED = 0
_NOT_ONE_HOT = 255
_ONE_HOT_EPS = 1e-6
_EXACT = 1e-9  # residual (voxels) of an exact rigid pre-image
_WANDER = 2.0  # residual (output voxels) under which a step out of the loaded weights is a miss
_STALL = 0.9  # a fixed-point start is dropped when its residual shrinks by less than this factor
_CELL_FACTOR = 3.0  # a coarse cell is interpolated when its probes' residuals are below this * tolerance
_MIXED_STARTS = 1  # starts (the nearest valid nodes' pre-images) per voxel of a mixed coarse cell
_NEWTON_FROM = 8.0  # residual (output voxels) up to which a failed fixed point in the body is handed to Newton
_NEWTON_STEP = 0.1  # finite-difference step of Newton's Jacobian, in voxels of the weight grid
_NEWTON_HALVINGS = 4  # step halvings of Newton's line search
_NEWTON_PATIENCE, _NEWTON_PROGRESS = 2, 0.5  # Newton stops when after this many steps the residual has not halved
# kernel status codes
_INVALID, _VALID, _MISS = 0, 1, 2
# coarse cell classes (see _cell_row)
_CELL_EMPTY, _CELL_INTERPOLATE, _CELL_SOLVE, _CELL_MIXED = 0, 1, 2, 3


@njit(cache=True)
def _grow_one_hot_boxes(onehot: np.ndarray, offset: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Grow the (J, 3) zyx index boxes ``lo``/``hi`` with the one-hot voxels of ``onehot`` (whose
    first voxel sits at ``offset`` of the full grid), in place."""
    nz, ny, nx = onehot.shape
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                code = onehot[z, y, x]
                if code == _NOT_ONE_HOT or code == _NOT_LOADED:
                    continue
                b = code - 1
                g0, g1, g2 = z + offset[0], y + offset[1], x + offset[2]
                lo[b, 0] = min(lo[b, 0], g0)
                lo[b, 1] = min(lo[b, 1], g1)
                lo[b, 2] = min(lo[b, 2], g2)
                hi[b, 0] = max(hi[b, 0], g0)
                hi[b, 1] = max(hi[b, 1], g1)
                hi[b, 2] = max(hi[b, 2], g2)


# ============================================================================ numba kernels


@njit(fastmath=False, cache=True, inline="always")
def _one_hot_bone(bones, weights):
    """The bone of one voxel's (bone, weight) pairs (two length-K rows) when its weights are
    one-hot, else -1."""
    k = bones.shape[0]
    best = 0
    for s in range(1, k):
        if weights[s] > weights[best]:
            best = s
    rest = 0.0
    for s in range(k):
        if s != best:
            rest += weights[s]
    if weights[best] >= 1.0 - _ONE_HOT_EPS and rest <= _ONE_HOT_EPS:
        return int(bones[best])
    return -1


@njit(parallel=True, fastmath=False, cache=True)
def _one_hot_map(idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Bone + 1 of every voxel whose weights are one-hot, 255 elsewhere; shape (Z, Y, X) uint8."""
    nz, ny, nx, k = idx.shape
    out = np.empty((nz, ny, nx), np.uint8)
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                b = _one_hot_bone(idx[z, y, x], w[z, y, x])
                out[z, y, x] = b + 1 if b >= 0 else _NOT_ONE_HOT
    return out


@njit(parallel=True, fastmath=False, cache=True)
def _matrix_field(idx: np.ndarray, w: np.ndarray, fwd: np.ndarray) -> np.ndarray:
    """Linear-blend matrix of every voxel, ``sum_k w_k T_k`` (weights renormalised; a voxel with
    no positive weight takes its first bone): shape (Z, Y, X, 12) float32, rows of the 3x4."""
    nz, ny, nx, k = idx.shape
    out = np.empty((nz, ny, nx, 12), np.float32)
    for z in prange(nz):
        acc = np.empty(12)
        for y in range(ny):
            for x in range(nx):
                total = 0.0
                for s in range(k):
                    if w[z, y, x, s] > 0:
                        total += w[z, y, x, s]
                for i in range(12):
                    acc[i] = 0.0
                if total > 0.0:
                    for s in range(k):
                        wv = w[z, y, x, s]
                        if wv > 0:
                            b = idx[z, y, x, s]
                            a = wv / total
                            for r in range(3):
                                for c in range(4):
                                    acc[r * 4 + c] += a * fwd[b, r, c]
                else:
                    b = idx[z, y, x, 0]
                    for r in range(3):
                        for c in range(4):
                            acc[r * 4 + c] = fwd[b, r, c]
                for i in range(12):
                    out[z, y, x, i] = acc[i]
    return out


@njit(parallel=True, fastmath=False, cache=True)
def _presence(idx: np.ndarray, w: np.ndarray, nbones: int, block: int) -> np.ndarray:
    """Whether each bone has positive weight in each block: (BZ, BY, BX, J) bool."""
    nz, ny, nx, k = idx.shape
    bz, by, bx = (nz + block - 1) // block, (ny + block - 1) // block, (nx + block - 1) // block
    out = np.zeros((bz, by, bx, nbones), np.bool_)
    for t in prange(bz * by):
        cz, cy = t // by, t % by
        for z in range(cz * block, min(nz, cz * block + block)):
            for y in range(cy * block, min(ny, cy * block + block)):
                for x in range(nx):
                    for s in range(k):
                        if w[z, y, x, s] > 0:
                            out[cz, cy, x // block, idx[z, y, x, s]] = True
    return out


@njit(fastmath=False, cache=True, inline="always")
def _cell_elements(lay, gz0, gy0, gx0, gz1, gy1, gx1):
    """Element offsets of the index box [g0, g1] (voxels of the full grid, zyx) in the flat arrays of
    ``lay``: (whether both corners lie in its region, x0, y0, z0, x1, y1, z1), the element of voxel
    (z, y, x) being ``z + y + x`` of its offsets; zeros when a corner lies outside."""
    ix0, iy0, iz0 = gx0 - lay.offset[2], gy0 - lay.offset[1], gz0 - lay.offset[0]
    ix1, iy1, iz1 = gx1 - lay.offset[2], gy1 - lay.offset[1], gz1 - lay.offset[0]
    if (ix0 < 0 or iy0 < 0 or iz0 < 0 or ix1 >= lay.x.shape[0] or iy1 >= lay.y.shape[0]
            or iz1 >= lay.z.shape[0]):
        return False, 0, 0, 0, 0, 0, 0
    return True, lay.x[ix0], lay.y[iy0], lay.z[iz0], lay.x[ix1], lay.y[iy1], lay.z[iz1]


@njit(fastmath=False, cache=True, inline="always")
def _weight_cell(x0, x1, x2, wpi, wfull, wlay, winterp):
    """The trilinear cell of physical x in the weight grid: (whether its corners lie in the
    region of ``wlay``, the corners' element offsets along x, y, z (``wlay``'s tables; an element
    is the sum of its three), the fractions)."""
    nz, ny, nx = wfull[0], wfull[1], wfull[2]
    ux, uy, uz = _affine(wpi, x0, x1, x2)
    ux = min(max(ux, 0.0), nx - 1.0)
    uy = min(max(uy, 0.0), ny - 1.0)
    uz = min(max(uz, 0.0), nz - 1.0)
    if winterp == 1:
        ix0 = int(math.floor(ux + 0.5))
        iy0 = int(math.floor(uy + 0.5))
        iz0 = int(math.floor(uz + 0.5))
        ix1, iy1, iz1 = ix0, iy0, iz0
        fx = fy = fz = 0.0
    else:
        ix0 = min(int(math.floor(ux)), max(nx - 2, 0))
        iy0 = min(int(math.floor(uy)), max(ny - 2, 0))
        iz0 = min(int(math.floor(uz)), max(nz - 2, 0))
        ix1, iy1, iz1 = min(ix0 + 1, nx - 1), min(iy0 + 1, ny - 1), min(iz0 + 1, nz - 1)
        fx, fy, fz = ux - ix0, uy - iy0, uz - iz0
    ok, ex0, ey0, ez0, ex1, ey1, ez1 = _cell_elements(wlay, iz0, iy0, ix0, iz1, iy1, ix1)
    return ok, ex0, ey0, ez0, ex1, ey1, ez1, fx, fy, fz


@njit(fastmath=False, cache=True, inline="always")
def _unloaded(onehot, ix0, iy0, iz0, ix1, iy1, iz1):
    """Whether a corner of the cell (element offsets of :func:`_weight_cell`) lies in a tile of
    the region that was not read."""
    return (onehot[iz0 + iy0 + ix0] == _NOT_LOADED or onehot[iz0 + iy0 + ix1] == _NOT_LOADED
            or onehot[iz0 + iy1 + ix0] == _NOT_LOADED or onehot[iz0 + iy1 + ix1] == _NOT_LOADED
            or onehot[iz1 + iy0 + ix0] == _NOT_LOADED or onehot[iz1 + iy0 + ix1] == _NOT_LOADED
            or onehot[iz1 + iy1 + ix0] == _NOT_LOADED or onehot[iz1 + iy1 + ix1] == _NOT_LOADED)


@njit(fastmath=False, cache=True, inline="always")
def _want(wanted, onehot, e):
    """Flag the tile of element ``e`` in ``wanted`` (one flag per tile of a tile-major layout whose
    tiles fill ``onehot`` exactly; empty where every tile is loaded): a miss there."""
    if wanted.shape[0] > 0:
        wanted[e // (onehot.shape[0] // wanted.shape[0])] = 1


@njit(fastmath=False, cache=True, inline="always")
def _want_cell(wanted, onehot, x0, x1, x2, wpi, wfull, wlay, winterp):
    """Flag the unloaded tiles of the trilinear cell of physical x (:func:`_want`)."""
    if wanted.shape[0] == 0:
        return
    inside, ix0, iy0, iz0, ix1, iy1, iz1, _, _, _ = _weight_cell(x0, x1, x2, wpi, wfull, wlay, winterp)
    if not inside:
        return
    for corner in range(8):
        e = ((iz1 if corner & 4 else iz0) + (iy1 if corner & 2 else iy0) + (ix1 if corner & 1 else ix0))
        if onehot[e] == _NOT_LOADED:
            _want(wanted, onehot, e)


@njit(fastmath=False, cache=True, inline="always")
def _uniform_bone(onehot, ix0, iy0, iz0, ix1, iy1, iz1):
    """The bone when all 8 corners are one-hot of the same bone, else -1."""
    b = onehot[iz0 + iy0 + ix0]
    if (b != _NOT_ONE_HOT and b != _NOT_LOADED and onehot[iz0 + iy0 + ix1] == b and onehot[iz0 + iy1 + ix0] == b
            and onehot[iz0 + iy1 + ix1] == b and onehot[iz1 + iy0 + ix0] == b
            and onehot[iz1 + iy0 + ix1] == b and onehot[iz1 + iy1 + ix0] == b
            and onehot[iz1 + iy1 + ix1] == b):
        return int(b) - 1
    return -1


@njit(fastmath=False, cache=True, inline="always")
def _touches_bone(onehot, ix0, iy0, iz0, ix1, iy1, iz1, b):
    """Whether a corner of the cell is one-hot of bone ``b``."""
    b = b + 1
    return (onehot[iz0 + iy0 + ix0] == b or onehot[iz0 + iy0 + ix1] == b or onehot[iz0 + iy1 + ix0] == b
            or onehot[iz0 + iy1 + ix1] == b or onehot[iz1 + iy0 + ix0] == b or onehot[iz1 + iy0 + ix1] == b
            or onehot[iz1 + iy1 + ix0] == b or onehot[iz1 + iy1 + ix1] == b)


@njit(fastmath=False, cache=True, inline="always")
def _eval_blend(x0, x1, x2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                touched, m):
    """Blended transform at physical point x into ``m`` (3x4 flattened, 12).

    Returns the one-hot bone when every interpolation corner is one-hot of the same bone, -1 for
    a blended transform, -2 when the weights needed lie outside the loaded region.  With an empty
    ``onehot`` (the scan conversion's, :mod:`volpipe.scan_conversion`, which reads every weight it
    needs and does not build the map) the weights are always blended.
    """
    inside, ix0, iy0, iz0, ix1, iy1, iz1, fx, fy, fz = _weight_cell(x0, x1, x2, wpi, wfull, wlay, winterp)
    with_map = onehot.shape[0] > 0
    if not inside or (with_map and _unloaded(onehot, ix0, iy0, iz0, ix1, iy1, iz1)):
        return -2
    b = _uniform_bone(onehot, ix0, iy0, iz0, ix1, iy1, iz1) if with_map else -1
    if b >= 0:
        for r in range(3):
            for c in range(4):
                m[r * 4 + c] = fwd[b, r, c]
        return int(b)
    if field.shape[0] > 0:
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        c0, c1, c2, c3 = gz * gy * gx, gz * gy * fx, gz * fy * gx, gz * fy * fx
        c4, c5, c6, c7 = fz * gy * gx, fz * gy * fx, fz * fy * gx, fz * fy * fx
        for i in range(12):
            m[i] = (c0 * field[iz0 + iy0 + ix0, i] + c1 * field[iz0 + iy0 + ix1, i]
                    + c2 * field[iz0 + iy1 + ix0, i] + c3 * field[iz0 + iy1 + ix1, i]
                    + c4 * field[iz1 + iy0 + ix0, i] + c5 * field[iz1 + iy0 + ix1, i]
                    + c6 * field[iz1 + iy1 + ix0, i] + c7 * field[iz1 + iy1 + ix1, i])
        return -1
    k = widx.shape[1]
    nt = 0
    for corner in range(8):
        if corner & 1:
            cx, jx = fx, ix1
        else:
            cx, jx = 1.0 - fx, ix0
        if corner & 2:
            cy, jy = fy, iy1
        else:
            cy, jy = 1.0 - fy, iy0
        if corner & 4:
            cz, jz = fz, iz1
        else:
            cz, jz = 1.0 - fz, iz0
        cw = cx * cy * cz
        if cw <= 0.0:
            continue
        for s in range(k):
            wv = wval[jz + jy + jx, s]
            if wv > 0.0:
                bb = widx[jz + jy + jx, s]
                if acc[bb] == 0.0:
                    touched[nt] = bb
                    nt += 1
                acc[bb] += cw * wv
    return _blend_matrix(acc, touched, nt, widx[iz0 + iy0 + ix0, 0], fwd, dq, blend, m)


@njit(fastmath=False, cache=True, inline="always")
def _blend_matrix(acc, touched, nt, fallback, fwd, dq, blend, m):
    """The blend of the per-bone weights ``acc`` (of the ``nt`` bones in ``touched``) into ``m``
    (3x4 flattened), leaving ``acc`` zero: linear (``blend`` 0) or dual-quaternion; bone
    ``fallback``'s own transform when no weight is positive.  Returns the fallback bone then,
    else -1."""
    total = 0.0
    for t in range(nt):
        total += acc[touched[t]]
    if nt == 0 or total <= 0.0:
        bb = fallback
        for t in range(nt):
            acc[touched[t]] = 0.0
        for r in range(3):
            for c in range(4):
                m[r * 4 + c] = fwd[bb, r, c]
        return int(bb)
    if blend == 0:
        for i in range(12):
            m[i] = 0.0
        for t in range(nt):
            bb = touched[t]
            a = acc[bb] / total
            acc[bb] = 0.0
            for r in range(3):
                for c in range(4):
                    m[r * 4 + c] += a * fwd[bb, r, c]
        return -1
    # dual-quaternion blending, signs aligned with the dominant bone
    piv = touched[0]
    for t in range(1, nt):
        if acc[touched[t]] > acc[piv]:
            piv = touched[t]
    rw = rx = ry = rz = dw = dx = dy = dz = 0.0
    for t in range(nt):
        bb = touched[t]
        a = acc[bb] / total
        acc[bb] = 0.0
        dot = dq[bb, 0] * dq[piv, 0] + dq[bb, 1] * dq[piv, 1] + dq[bb, 2] * dq[piv, 2] + dq[bb, 3] * dq[piv, 3]
        if dot < 0.0:
            a = -a
        rw += a * dq[bb, 0]
        rx += a * dq[bb, 1]
        ry += a * dq[bb, 2]
        rz += a * dq[bb, 3]
        dw += a * dq[bb, 4]
        dx += a * dq[bb, 5]
        dy += a * dq[bb, 6]
        dz += a * dq[bb, 7]
    n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    rw, rx, ry, rz = rw / n, rx / n, ry / n, rz / n
    dw, dx, dy, dz = dw / n, dx / n, dy / n, dz / n
    m[0] = 1.0 - 2.0 * (ry * ry + rz * rz)
    m[1] = 2.0 * (rx * ry - rw * rz)
    m[2] = 2.0 * (rx * rz + rw * ry)
    m[4] = 2.0 * (rx * ry + rw * rz)
    m[5] = 1.0 - 2.0 * (rx * rx + rz * rz)
    m[6] = 2.0 * (ry * rz - rw * rx)
    m[8] = 2.0 * (rx * rz - rw * ry)
    m[9] = 2.0 * (ry * rz + rw * rx)
    m[10] = 1.0 - 2.0 * (rx * rx + ry * ry)
    # t = 2 * vec(dual * conj(real))
    m[3] = 2.0 * (-dw * rx + dx * rw - dy * rz + dz * ry)
    m[7] = 2.0 * (-dw * ry + dx * rz + dy * rw - dz * rx)
    m[11] = 2.0 * (-dw * rz - dx * ry + dy * rx + dz * rw)
    return -1


@njit(fastmath=False, cache=True, inline="always")
def _blend_scratch(nbones, k):
    """Scratch arrays of :func:`_eval_blend`, allocated once per row: per-bone weight sums (zeros,
    which it leaves zero), the bones it touched, and the blended 3x4 matrix (flattened)."""
    return np.zeros(nbones), np.empty(8 * k, np.int64), np.empty(12)


@njit(fastmath=False, cache=True, inline="always")
def _invert_apply(m, y0, y1, y2, x):
    """x = A^-1 (y - t) for m = [A | t] (3x4 flattened); False when A is singular."""
    a, b, c, d = m[0], m[1], m[2], m[3]
    e, f, g, h = m[4], m[5], m[6], m[7]
    i, j, k, l_ = m[8], m[9], m[10], m[11]
    c00 = f * k - g * j
    c01 = g * i - e * k
    c02 = e * j - f * i
    det = a * c00 + b * c01 + c * c02
    if abs(det) < 1e-12:
        return False
    r0, r1, r2 = y0 - d, y1 - h, y2 - l_
    inv = 1.0 / det
    x[0] = (c00 * r0 + (c * j - b * k) * r1 + (b * g - c * f) * r2) * inv
    x[1] = (c01 * r0 + (a * k - c * i) * r1 + (c * e - a * g) * r2) * inv
    x[2] = (c02 * r0 + (b * i - a * j) * r1 + (a * f - b * e) * r2) * inv
    return True


@njit(fastmath=False, cache=True, inline="always")
def _residual_norm(m, x0, x1, x2, y0, y1, y2, pout):
    """|m x - y| in output voxels, for m = [A | t] (3x4 flattened, 12) and ``pout`` the output
    grid's physical-to-index 3x3."""
    return _output_norm(pout, m[0] * x0 + m[1] * x1 + m[2] * x2 + m[3] - y0,
                        m[4] * x0 + m[5] * x1 + m[6] * x2 + m[7] - y1,
                        m[8] * x0 + m[9] * x1 + m[10] * x2 + m[11] - y2)


@njit(fastmath=False, cache=True, inline="always")
def _output_norm(pout, d0, d1, d2):
    """Length in output voxels of the physical vector d."""
    v0 = pout[0, 0] * d0 + pout[0, 1] * d1 + pout[0, 2] * d2
    v1 = pout[1, 0] * d0 + pout[1, 1] * d1 + pout[1, 2] * d2
    v2 = pout[2, 0] * d0 + pout[2, 1] * d1 + pout[2, 2] * d2
    return math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)


@njit(fastmath=False, cache=True, inline="always")
def _affine(a, x0, x1, x2):
    """The first 3 rows of affine matrix ``a`` applied to (x0, x1, x2)."""
    return (a[0, 0] * x0 + a[0, 1] * x1 + a[0, 2] * x2 + a[0, 3],
            a[1, 0] * x0 + a[1, 1] * x1 + a[1, 2] * x2 + a[1, 3],
            a[2, 0] * x0 + a[2, 1] * x1 + a[2, 2] * x2 + a[2, 3])


# _solve and _residual_at hold the blend (_eval_blend): they are called, not inlined into their
# many call sites, which keeps the compilation of _run_parallel / _run_serial near 2 minutes each
# instead of 10 (the call costs some 8 % of the in-memory SSD's time).  The called kernels that
# allocate nothing are compiled without numba's reference counting (_nrt=False): a function that
# passes its arrays on to another call otherwise counts references to every one of them on entry
# and exit, which two threads sharing the arrays pay for (about 12 % of the in-memory SSD)
@njit(fastmath=False, cache=True, _nrt=False)
def _solve(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot, wanted,
           field, fwd, dq, blend, winterp, acc, touched, m):
    """Fixed point x <- M(x)^-1 y from x; best point into xb. Returns (residual_vox, miss).

    ``miss``: the weights needed were not loaded, at the start or within ``_WANDER`` output
    voxels of a pre-image (their tiles then flagged in ``wanted``).
    """
    best = np.inf
    last = np.inf
    for it in range(iterations + 1):
        code = _eval_blend(x[0], x[1], x[2], wpi, wfull, wlay, widx, wval, onehot, field, fwd,
                           dq, blend, winterp, acc, touched, m)
        if code == -2:  # the weights there were not read (a block of the chunked path)
            # the start itself, or a step from near convergence: the block needs more of the
            # stores; a step of a start that is far from converging just ends that start
            if it == 0 or last <= _WANDER:
                _want_cell(wanted, onehot, x[0], x[1], x[2], wpi, wfull, wlay, winterp)
                return best, True
            return best, False
        rn = _residual_norm(m, x[0], x[1], x[2], y0, y1, y2, pout)
        if rn < best:
            best = rn
            xb[0], xb[1], xb[2] = x[0], x[1], x[2]
        if (rn <= tol and (code < 0 or rn <= _EXACT)) or it == iterations:
            break  # accepted; in a one-hot cell one more step lands on the exact T_b^-1 y
        if it >= 1 and rn > _STALL * last:
            break  # not contracting: this start does not lead to a pre-image
        last = rn
        if not _invert_apply(m, y0, y1, y2, x):
            break
    return best, False


@njit(fastmath=False, cache=True, _nrt=False)
def _mapped(x0, x1, x2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc, touched, m,
            f, at):
    """Posed position ``M(x) x`` of physical x into ``f[at:at + 3]``; False when the weights at x
    are not loaded."""
    code = _eval_blend(x0, x1, x2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                       touched, m)
    if code == -2:
        return False
    f[at] = m[0] * x0 + m[1] * x1 + m[2] * x2 + m[3]
    f[at + 1] = m[4] * x0 + m[5] * x1 + m[6] * x2 + m[7]
    f[at + 2] = m[8] * x0 + m[9] * x1 + m[10] * x2 + m[11]
    return True


@njit(fastmath=False, cache=True, _nrt=False)
def _newton(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd,
            dq, blend, winterp, acc, touched, m, scratch):
    """Damped Newton on ``F(x) = M(x) x - y`` from x, for the points where the fixed point
    ``x <- M(x)^-1 y`` does not contract.  The fixed point leaves out the weights' own change
    with x: along a weight ramp whose bones move apart by d, its error is multiplied by
    ``-d * dw/dx`` at every step, so it diverges wherever the blend stretches the tissue to more
    than twice its length (over a flexed joint, between bones that separate), though the
    pre-image there is unique.

    The Jacobian of F is taken by forward differences (``_NEWTON_STEP`` voxels of the weight
    grid) and each step is halved until the residual falls (at most ``_NEWTON_HALVINGS`` times);
    it gives up when ``_NEWTON_PATIENCE`` steps have not halved the residual (quadratic
    convergence near a root halves it at every step; a slower fall is a minimum of |F|, the crease
    of a fold, that is no root).
    Best point into ``xb``; returns (its residual in output voxels, miss) as :func:`_solve`.
    ``scratch``: 15 floats.
    """
    h = 0.0
    for r in range(3):
        h = max(h, math.sqrt(wpi[r, 0] ** 2 + wpi[r, 1] ** 2 + wpi[r, 2] ** 2))
    h = _NEWTON_STEP / h  # mm
    f, jac = scratch[0:6], scratch[6:15]
    if not _mapped(x[0], x[1], x[2], wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                   touched, m, f, 0):
        _want_cell(wanted, onehot, x[0], x[1], x[2], wpi, wfull, wlay, winterp)
        return np.inf, True
    rn = _output_norm(pout, f[0] - y0, f[1] - y1, f[2] - y2)
    start = rn
    xb[0], xb[1], xb[2] = x[0], x[1], x[2]
    for it in range(iterations):
        if rn <= tol or (it >= _NEWTON_PATIENCE and rn > _NEWTON_PROGRESS * start):
            break  # converged, or stuck at a fold's crease (a minimum of |F| that is not a root)
        for c in range(3):
            t0 = x[0] + (h if c == 0 else 0.0)
            t1 = x[1] + (h if c == 1 else 0.0)
            t2 = x[2] + (h if c == 2 else 0.0)
            if not _mapped(t0, t1, t2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                           touched, m, f, 3):
                _want_cell(wanted, onehot, t0, t1, t2, wpi, wfull, wlay, winterp)
                return rn, True
            for r in range(3):
                jac[r * 3 + c] = (f[3 + r] - f[r]) / h
        a, b, c_, d, e, g, i, j, k = jac[0], jac[1], jac[2], jac[3], jac[4], jac[5], jac[6], jac[7], jac[8]
        c00, c01, c02 = e * k - g * j, g * i - d * k, d * j - e * i
        det = a * c00 + b * c01 + c_ * c02
        if abs(det) < 1e-12:
            break
        r0, r1, r2 = y0 - f[0], y1 - f[1], y2 - f[2]
        s0 = (c00 * r0 + (c_ * j - b * k) * r1 + (b * g - c_ * e) * r2) / det
        s1 = (c01 * r0 + (a * k - c_ * i) * r1 + (c_ * d - a * g) * r2) / det
        s2 = (c02 * r0 + (b * i - a * j) * r1 + (a * e - b * d) * r2) / det
        step = 1.0
        improved = False
        for _h in range(_NEWTON_HALVINGS + 1):
            t0, t1, t2 = x[0] + step * s0, x[1] + step * s1, x[2] + step * s2
            if not _mapped(t0, t1, t2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                           touched, m, f, 3):
                if rn <= _WANDER:
                    _want_cell(wanted, onehot, t0, t1, t2, wpi, wfull, wlay, winterp)
                    return rn, True
                step *= 0.5
                continue
            rt = _output_norm(pout, f[3] - y0, f[4] - y1, f[5] - y2)
            if rt < rn:
                x[0], x[1], x[2] = t0, t1, t2
                f[0], f[1], f[2] = f[3], f[4], f[5]
                rn = rt
                improved = True
                break
            step *= 0.5
        if not improved:
            break
        xb[0], xb[1], xb[2] = x[0], x[1], x[2]
    return rn, False


@njit(fastmath=False, cache=True, _nrt=False)
def _rescue(y0, y1, y2, best, xs, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, max_res, wpi, wfull, wlay,
            widx, wval, onehot, wanted, field, fwd, dq, blend, winterp, acc, touched, m, scratch):
    """Newton (:func:`_newton`) from ``xs``, the best point of the fixed point's starts, when
    those left physical y without a pre-image (``max_res < best <= _NEWTON_FROM``) and ``xs``
    lies in the rest grid and in the body (tissue must not tear; with no body mask, anywhere in
    the grid).  Updates ``xs``; returns (best residual, miss), a miss also when the body at
    ``xs`` was not read.  The callers test the residual, and that the weights are trilinear
    (``winterp == 0``: nearest-voxel weights are piecewise constant, without the derivatives
    Newton needs), before the call, which costs as much as a short solve."""
    if not _inside(rfull, rpi, xs[0], xs[1], xs[2]):
        return best, False
    inb = _in_body(body, rlay, rfull, rpi, xs[0], xs[1], xs[2]) if body.shape[0] > 0 else 1
    if inb == 2:
        return best, True
    if inb == 0:
        return best, False
    x[0], x[1], x[2] = xs[0], xs[1], xs[2]
    rn, miss = _newton(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot, wanted,
                       field, fwd, dq, blend, winterp, acc, touched, m, scratch)
    if rn < best:
        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
        return rn, miss
    return best, miss


@njit(fastmath=False, cache=True, inline="always")
def _sample(rest, rlay, rfull, rpi, x0, x1, x2, nearest, default):
    """Rest value at physical x: (value, inside, miss)."""
    ux, uy, uz = _affine(rpi, x0, x1, x2)
    return _sample_index(rest, rlay, rfull, ux, uy, uz, nearest, default)


@njit(fastmath=False, cache=True, inline="always")
def _sample_index(rest, rlay, rfull, ux, uy, uz, nearest, default):
    """Rest value at continuous index (x, y, z), through ``rlay``'s tables: (value, inside, miss:
    the voxels needed lie outside the layout's region)."""
    inside, ix0, iy0, iz0, fx, fy, fz = _rest_cell(rfull, ux, uy, uz, nearest)
    if not inside:
        return default, False, False
    if nearest:
        ok, ex, ey, ez, _, _, _ = _cell_elements(rlay, iz0, iy0, ix0, iz0, iy0, ix0)
        if not ok:
            return default, True, True
        return rest[ez + ey + ex], True, False
    nz, ny, nx = rfull[0], rfull[1], rfull[2]
    ok, ix0, iy0, iz0, ix1, iy1, iz1 = _cell_elements(rlay, iz0, iy0, ix0, min(iz0 + 1, nz - 1),
                                                      min(iy0 + 1, ny - 1), min(ix0 + 1, nx - 1))
    if not ok:
        return default, True, True
    return _trilinear(rest, iz0, iy0, ix0, iz1, iy1, ix1, fx, fy, fz), True, False


@njit(fastmath=False, cache=True, inline="always")
def _dense_box(rlay, rfull):
    """The box that dense layout ``rlay`` holds, for :func:`_sample_dense`: its first voxel (z, y,
    x), its lengths (z, y, x) and whether it is the whole grid of shape ``rfull``.  Taken once,
    before a loop over voxels: read from the layout at every voxel, they made the sampling five
    times slower."""
    bz, by, bx = rlay.z.shape[0], rlay.y.shape[0], rlay.x.shape[0]
    oz, oy, ox = rlay.offset[0], rlay.offset[1], rlay.offset[2]
    whole = oz == 0 and oy == 0 and ox == 0 and bz == rfull[0] and by == rfull[1] and bx == rfull[2]
    return oz, oy, ox, bz, by, bx, whole


@njit(fastmath=False, cache=True, inline="always")
def _sample_dense(rest, rfull, held, ux, uy, uz, nearest, default):
    """Value of the rest grid (full shape ``rfull``) at continuous index (x, y, z), from a box of it
    held in C order (flat; ``held``, the box of a dense layout: :func:`_dense_box`): (value,
    inside), not inside where the voxels needed lie outside the box.

    :func:`_sample` for a rest array held in one box (the whole grid in memory), whose element
    offsets are products, not table look-ups (a third faster in the scan conversion's inner
    loop)."""
    inside, ix0, iy0, iz0, fx, fy, fz = _rest_cell(rfull, ux, uy, uz, nearest)
    if not inside:
        return default, False
    oz, oy, ox, bz, by, bx, whole = held
    iz0 -= oz
    iy0 -= oy
    ix0 -= ox
    sz = 0 if nearest or iz0 + oz + 1 >= rfull[0] else 1
    sy = 0 if nearest or iy0 + oy + 1 >= rfull[1] else 1
    sx = 0 if nearest or ix0 + ox + 1 >= rfull[2] else 1
    # the whole grid holds every cell that _rest_cell gives
    if not whole and (iz0 < 0 or iy0 < 0 or ix0 < 0 or iz0 + sz >= bz or iy0 + sy >= by or ix0 + sx >= bx):
        return default, False
    ez, ey = iz0 * by * bx, iy0 * bx
    if nearest:
        return rest[ez + ey + ix0], True
    return _trilinear(rest, ez, ey, ix0, ez + sz * by * bx, ey + sy * bx, ix0 + sx, fx, fy, fz), True


@njit(fastmath=False, cache=True, inline="always")
def _rest_cell(rfull, ux, uy, uz, nearest):
    """The rest voxel at continuous index (x, y, z): (whether it lies in the grid, within half a
    voxel; the nearest voxel's index (x, y, z) when ``nearest``, else the trilinear cell's first
    corner and the fractions)."""
    nz, ny, nx = rfull[0], rfull[1], rfull[2]
    if ux < -0.5 or uy < -0.5 or uz < -0.5 or ux > nx - 0.5 or uy > ny - 0.5 or uz > nz - 0.5:
        return False, 0, 0, 0, 0.0, 0.0, 0.0
    ux = min(max(ux, 0.0), nx - 1.0)
    uy = min(max(uy, 0.0), ny - 1.0)
    uz = min(max(uz, 0.0), nz - 1.0)
    if nearest:
        return True, int(math.floor(ux + 0.5)), int(math.floor(uy + 0.5)), int(math.floor(uz + 0.5)), 0.0, 0.0, 0.0
    ix0 = min(int(math.floor(ux)), max(nx - 2, 0))
    iy0 = min(int(math.floor(uy)), max(ny - 2, 0))
    iz0 = min(int(math.floor(uz)), max(nz - 2, 0))
    return True, ix0, iy0, iz0, ux - ix0, uy - iy0, uz - iz0


@njit(fastmath=False, cache=True, inline="always")
def _trilinear(rest, ez0, ey0, ex0, ez1, ey1, ex1, fx, fy, fz):
    """Trilinear interpolation of flat ``rest`` between the elements ``ez + ey + ex`` of a cell's
    corners, at fractions (fx, fy, fz)."""
    c00 = rest[ez0 + ey0 + ex0] * (1.0 - fx) + rest[ez0 + ey0 + ex1] * fx
    c01 = rest[ez0 + ey1 + ex0] * (1.0 - fx) + rest[ez0 + ey1 + ex1] * fx
    c10 = rest[ez1 + ey0 + ex0] * (1.0 - fx) + rest[ez1 + ey0 + ex1] * fx
    c11 = rest[ez1 + ey1 + ex0] * (1.0 - fx) + rest[ez1 + ey1 + ex1] * fx
    c0 = c00 * (1.0 - fy) + c01 * fy
    c1 = c10 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@njit(fastmath=False, cache=True, inline="always")
def _inside(rfull, rpi, x0, x1, x2):
    """Whether physical x lies in the rest grid (continuous index within half a voxel)."""
    ux, uy, uz = _affine(rpi, x0, x1, x2)
    return not (ux < -0.5 or uy < -0.5 or uz < -0.5 or ux > rfull[2] - 0.5 or uy > rfull[1] - 0.5
                or uz > rfull[0] - 0.5)


@njit(fastmath=False, cache=True, inline="always")
def _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, wanted, lo, hi, presence, ptile,
                dominant):
    """Bone j's start ``T_j^-1 y`` into ``x``: -1 when outside the bone's influence box or in a
    tile without its weight, 2 when the weights there were not read (its tile then flagged in
    ``wanted``), else 1 when the nearest
    voxel carries weight of j (with ``dominant``: when j is its largest weight) and 0 when not."""
    x[0], x[1], x[2] = _affine(inv[j], y0, y1, y2)
    ux, uy, uz = _affine(wpi, x[0], x[1], x[2])
    if (ux < lo[j, 0] - 1.0 or ux > hi[j, 0] + 1.0 or uy < lo[j, 1] - 1.0
            or uy > hi[j, 1] + 1.0 or uz < lo[j, 2] - 1.0 or uz > hi[j, 2] + 1.0):
        return -1
    gx = min(max(int(math.floor(ux + 0.5)), 0), wfull[2] - 1)
    gy = min(max(int(math.floor(uy + 0.5)), 0), wfull[1] - 1)
    gz = min(max(int(math.floor(uz + 0.5)), 0), wfull[0] - 1)
    if not presence[gz // ptile, gy // ptile, gx // ptile, j]:
        return -1  # no weight of bone j anywhere in that tile
    ok, ex, ey, ez, _, _, _ = _cell_elements(wlay, gz, gy, gx, gz, gy, gx)
    if not ok:
        return 2
    v = ez + ey + ex
    if onehot[v] == _NOT_LOADED:
        _want(wanted, onehot, v)
        return 2
    for s in range(1 if dominant else widx.shape[1]):
        if widx[v, s] == j and wval[v, s] > 0.0:
            return 1
    return 0


@njit(fastmath=False, cache=True, inline="always")
def _in_body(body, rlay, rfull, rpi, x0, x1, x2):
    """Body mask (on the rest grid, read from ``rlay``) at the voxel nearest physical x: 1 inside,
    0 outside, 2 when that voxel was not read."""
    ux, uy, uz = _affine(rpi, x0, x1, x2)
    ix = min(max(int(math.floor(ux + 0.5)), 0), rfull[2] - 1)
    iy = min(max(int(math.floor(uy + 0.5)), 0), rfull[1] - 1)
    iz = min(max(int(math.floor(uz + 0.5)), 0), rfull[0] - 1)
    ok, ex, ey, ez, _, _, _ = _cell_elements(rlay, iz, iy, ix, iz, iy, ix)
    if not ok:
        return 2
    return 1 if body[ez + ey + ex] != 0 else 0


@njit(fastmath=False, cache=True, _nrt=False)
def _body_preimage(y0, y1, y2, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, wpi, wfull, wlay, widx,
                   wval, onehot, wanted, field, fwd, inv, dq, lo, hi, presence, ptile, blend, winterp, acc, touched, m):
    """A pre-image of physical y in the body, into ``xb``: (1 found, 0 none, 2 weights or body
    not read; residual).  Starts: every bone j's ``T_j^-1 y`` that lies in the body where j has
    the largest weight (a pre-image where another bone dominates is reached from that bone's)."""
    for j in range(fwd.shape[0]):
        code = _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, wanted, lo, hi, presence,
                           ptile, True)
        if code != 1 or _in_body(body, rlay, rfull, rpi, x[0], x[1], x[2]) != 1:
            continue
        rn, ms = _solve(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot, wanted,
                        field, fwd, dq, blend, winterp, acc, touched, m)
        if ms:
            return 2, rn
        if rn > tol:
            continue
        inb = _in_body(body, rlay, rfull, rpi, xb[0], xb[1], xb[2])
        if inb != 0:
            return inb, rn  # found, or the body there was not read
    return 0, np.inf


@njit(fastmath=False, cache=True, _nrt=False)
def _preimage(y0, y1, y2, have_start, xst, xs, skip, pout, iterations, tol, max_res, wpi, wfull,
              wlay, widx, wval, onehot, wanted, field, fwd, inv, dq, lo, hi, presence, ptile, blend, winterp,
              acc, touched, m, x, xb):
    """Pre-image of physical y into ``xs``. Returns (best residual in voxels, miss, searched).

    Starts: the given start ``xst`` (when ``have_start``), then bone j's ``T_j^-1 y`` for the
    bones whose influence box holds it and that carry weight at its nearest voxel, then (only if
    those find nothing) the other bones in their boxes.  ``skip`` drops the bone starts.
    """
    nb = fwd.shape[0]
    best = np.inf
    miss = False
    tried = False
    first = -1 if have_start else 0
    last = nb if skip else 2 * nb
    for cand in range(first, last):
        if cand >= 0:
            if best <= tol or (cand >= nb and (best <= max_res or tried)):
                break
            j = cand % nb
            code = _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, wanted, lo, hi,
                               presence, ptile, False)
            if code < 0:
                continue
            if code == 2:
                miss = True
                break
            if (code == 1) != (cand < nb):
                continue
            if cand < nb:
                tried = True
        else:
            x[0], x[1], x[2] = xst[0], xst[1], xst[2]
        rn, ms = _solve(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval,
                        onehot, wanted, field, fwd, dq, blend, winterp, acc, touched, m)
        if ms:
            miss = True
            break
        if rn < best:
            best = rn
            xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
    return best, miss, tried


@njit(fastmath=False, cache=True)
def _node_row(task, nodes_x, nodes_s, nodes_b, koff, step, seg_nodes, ofull, opm, pout, body, rlay, rfull, rpi,
              widx, wval, onehot, wanted, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, blend,
              winterp, iterations, tol, max_res):
    """Pre-images of one row of coarse nodes (node k sits at voxel min(k*step, n-1)).

    Each node starts from the previous node's pre-image along the row (restarting every
    ``seg_nodes`` nodes of the global lattice, so that any block aligned to the segments solves
    the same nodes), then from the bones' inverse transforms if that start does not converge.
    With a body mask, a node without a pre-image in the body then looks for one
    (:func:`_body_preimage`), which wins; ``nodes_b`` flags the nodes whose pre-image is in it.
    """
    kz_n, ky_n, kx_n = nodes_s.shape
    kz = task // ky_n
    ky = task % ky_n
    acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
    x = np.empty(3)
    xb = np.empty(3)
    xs = np.empty(3)
    xst = np.empty(3)
    scratch = np.empty(15)  # Newton's (_newton)
    have = False
    gz = min((kz + koff[0]) * step, ofull[0] - 1)
    gy = min((ky + koff[1]) * step, ofull[1] - 1)
    for kx in range(kx_n):
        if (kx + koff[2]) % seg_nodes == 0:
            have = False
        gx = min((kx + koff[2]) * step, ofull[2] - 1)
        y0, y1, y2 = _affine(opm, gx, gy, gz)
        best, miss, _ = _preimage(y0, y1, y2, have, xst, xs, False, pout, iterations, tol, max_res,
                                  wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd, inv, dq, lo, hi,
                                  presence, ptile, blend, winterp, acc, touched, m, x, xb)
        if not miss and winterp == 0 and max_res < best <= _NEWTON_FROM:  # (tested here: a call costs)
            best, miss = _rescue(y0, y1, y2, best, xs, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, max_res,
                                 wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp, acc,
                                 touched, m, scratch)
        valid = not miss and best <= max_res and _inside(rfull, rpi, xs[0], xs[1], xs[2])
        in_body = False
        if body.shape[0] > 0 and not miss:
            in_body = valid and _in_body(body, rlay, rfull, rpi, xs[0], xs[1], xs[2]) == 1
            if not in_body:
                code, _ = _body_preimage(y0, y1, y2, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, wpi,
                                         wfull, wlay, widx, wval, onehot, wanted, field, fwd, inv, dq, lo, hi,
                                         presence, ptile, blend, winterp, acc, touched, m)
                if code == 2:
                    miss = True
                elif code == 1 and _inside(rfull, rpi, xb[0], xb[1], xb[2]):
                    valid = in_body = True
                    xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
        nodes_b[kz, ky, kx] = in_body
        for i in range(3):
            nodes_x[kz, ky, kx, i] = xs[i]
        if miss:
            nodes_s[kz, ky, kx] = _MISS
            have = False
        elif valid:
            nodes_s[kz, ky, kx] = _VALID
            have = True
            xst[0], xst[1], xst[2] = xs[0], xs[1], xs[2]
        else:
            nodes_s[kz, ky, kx] = _INVALID
            have = False


@njit(fastmath=False, cache=True, _nrt=False)
def _residual_at(x0, x1, x2, y0, y1, y2, pout, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq,
                 blend, winterp, acc, touched, m):
    """|M(x) x - y| in output voxels; NaN when the weights at x are not loaded."""
    code = _eval_blend(x0, x1, x2, wpi, wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp,
                       acc, touched, m)
    if code == -2:
        return np.nan
    return _residual_norm(m, x0, x1, x2, y0, y1, y2, pout)


@njit(fastmath=False, cache=True)
def _cell_row(task, cells, nodes_x, nodes_s, koff, step, ofull, opm, pout, widx, wval, onehot,
              field, wlay, wfull, wpi, ptile, fwd, dq, blend, winterp, tol):
    """Class of each coarse cell of one row: how its voxels find their pre-images.

    ``_CELL_INTERPOLATE``: its 8 nodes have pre-images, the interpolated pre-images of its
    centre and of its 6 face centres have residuals below ``_CELL_FACTOR * tol`` (exact in a
    rigid cell), and the weights (and so, on a shared grid, the rest values) around all of its
    interpolated pre-images were read (:func:`_hull_loaded`); ``_CELL_SOLVE``: 8 nodes with
    pre-images, but the interpolation is not accurate enough; ``_CELL_MIXED``: some nodes have
    pre-images; ``_CELL_EMPTY``: none has.
    """
    cz_n, cy_n, cx_n = cells.shape
    cz = task // cy_n
    cy = task % cy_n
    acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
    t = np.empty(3)
    g = np.empty(3)
    glo = np.empty(3)
    ghi = np.empty(3)
    xi = np.empty(3)
    for cx in range(cx_n):
        nvalid = 0
        for corner in range(8):
            dz, dy, dx = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
            if nodes_s[cz + dz, cy + dy, cx + dx] == _VALID:
                nvalid += 1
        if nvalid == 0:
            cells[cz, cy, cx] = _CELL_EMPTY
            continue
        if nvalid < 8:
            cells[cz, cy, cx] = _CELL_MIXED
            continue
        for a in range(3):
            k = (cz, cy, cx)[a] + koff[a]
            glo[a] = min(k * step, ofull[a] - 1)
            ghi[a] = min((k + 1) * step, ofull[a] - 1)
        ok = True
        for probe in range(7):  # the centre, then the 6 face centres
            for a in range(3):
                t[a] = 0.5
            if probe > 0:
                t[(probe - 1) // 2] = float((probe - 1) % 2)
            for a in range(3):
                g[a] = glo[a] + t[a] * (ghi[a] - glo[a])
            xi[0] = xi[1] = xi[2] = 0.0
            for corner in range(8):
                dz, dy, dx = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
                c = ((t[0] if dz else 1.0 - t[0]) * (t[1] if dy else 1.0 - t[1])
                     * (t[2] if dx else 1.0 - t[2]))
                for i in range(3):
                    xi[i] += c * nodes_x[cz + dz, cy + dy, cx + dx, i]
            gx, gy, gz = g[2], g[1], g[0]
            y0, y1, y2 = _affine(opm, gx, gy, gz)
            rn = _residual_at(xi[0], xi[1], xi[2], y0, y1, y2, pout, wpi, wfull, wlay, widx, wval,
                              onehot, field, fwd, dq, blend, winterp, acc, touched, m)
            if not rn <= _CELL_FACTOR * tol:  # NaN (weights not loaded) fails too
                ok = False
                break
        if ok:
            ok = _hull_loaded(nodes_x, cz, cy, cx, wpi, wfull, wlay, onehot, ptile)
        cells[cz, cy, cx] = _CELL_INTERPOLATE if ok else _CELL_SOLVE


@njit(fastmath=False, cache=True, inline="always")
def _hull_loaded(nodes_x, cz, cy, cx, wpi, wfull, wlay, onehot, ptile):
    """Whether every trilinear cell of the weight grid met by the interpolated pre-images of
    coarse cell (cz, cy, cx) was read: the index box of its 8 nodes' pre-images (their convex
    hull holds every interpolated one), one voxel wider above, checked at its 8 corners, which
    is exact for boxes narrower than a tile (``ptile``) since tiles are read whole.
    """
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    for corner in range(8):
        dz, dy, dx = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
        ux, uy, uz = _affine(wpi, nodes_x[cz + dz, cy + dy, cx + dx, 0], nodes_x[cz + dz, cy + dy, cx + dx, 1],
                             nodes_x[cz + dz, cy + dy, cx + dx, 2])
        lo0, hi0 = min(lo0, uz), max(hi0, uz)
        lo1, hi1 = min(lo1, uy), max(hi1, uy)
        lo2, hi2 = min(lo2, ux), max(hi2, ux)
    iz0 = min(max(int(math.floor(lo0)), 0), wfull[0] - 1)
    iy0 = min(max(int(math.floor(lo1)), 0), wfull[1] - 1)
    ix0 = min(max(int(math.floor(lo2)), 0), wfull[2] - 1)
    iz1 = min(max(int(math.floor(hi0)) + 1, 0), wfull[0] - 1)
    iy1 = min(max(int(math.floor(hi1)) + 1, 0), wfull[1] - 1)
    ix1 = min(max(int(math.floor(hi2)) + 1, 0), wfull[2] - 1)
    if iz1 - iz0 >= ptile or iy1 - iy0 >= ptile or ix1 - ix0 >= ptile:
        return False
    ok, ex0, ey0, ez0, ex1, ey1, ez1 = _cell_elements(wlay, iz0, iy0, ix0, iz1, iy1, ix1)
    return ok and not _unloaded(onehot, ex0, ey0, ez0, ex1, ey1, ez1)


@njit(fastmath=False, cache=True, inline="always")
def _axis_t(g, k, step, n):
    """Interpolation parameter of voxel g between nodes k and k+1 along one axis."""
    a = min(k * step, n - 1)
    b = min((k + 1) * step, n - 1)
    return (g - a) / (b - a) if b > a else 0.0


@njit(fastmath=False, cache=True, inline="always")
def _set(out, status, residual, z, y, xi, value, code, res):
    out[z, y, xi] = value
    status[z, y, xi] = code
    residual[z, y, xi] = res


@njit(fastmath=False, cache=True)
def _voxel_row(task, out, status, residual, ooff, ofull, opm, pout, rest, body, rlay, rfull, rpi, widx, wval,
               onehot, wanted, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo, rigid_hi,
               blend, winterp, nearest, iterations, tol, max_res, default, seg, step, nodes_x, nodes_s, nodes_b,
               cells, koff, want_residual):
    """Every voxel of one output row (z, y) of the block.

    Per voxel: first the posed bones whose box holds it (bone priority: a rigid pre-image
    ``T_b^-1 y`` whose nearest weight voxel is one-hot of b wins, bone being solid); then by the
    class of its coarse cell: interpolated from the cell's nodes, solved from the interpolated start,
    solved from the pre-images of its valid nodes (mixed cells), or no pre-image (empty cells).
    Without coarse nodes (``step == 1``) every voxel is solved, warm-started from the previous
    voxel of its row segment.  With a body mask (``body`` not empty), a voxel left without a
    pre-image in the body (none, or one outside the body) and not taken by a bone is then tried
    from every bone's ``T_j^-1 y`` that lies in the body where j has the largest weight (a
    pre-image where another bone dominates is reached from that bone's start): one in the body wins (tissue is matter,
    the air around it is not; where the mapping folds, a fingertip pressed into the palm must
    not come out as the air that was there in the base pose).
    """
    bz, by, bx = out.shape
    z = task // by
    y = task % by
    nb = fwd.shape[0]
    acc, touched, m = _blend_scratch(nb, widx.shape[1])
    x = np.empty(3)
    xb = np.empty(3)
    xs = np.empty(3)
    xst = np.empty(3)
    xa = np.empty(3)
    xe = np.empty(3)
    xc = np.empty(3)
    xr = np.empty(3)
    use_body = body.shape[0] > 0
    settled = np.zeros(bx if use_body else 0, np.bool_)  # taken by a bone or in the body
    active = np.empty(nb, np.int64)
    corner_w = np.empty(8)
    scratch = np.empty(15)  # Newton's (_newton)
    gz = z + ooff[0]
    gy = y + ooff[1]
    nact = 0
    for b in range(nb):
        if rigid_lo[b, 0] <= gz <= rigid_hi[b, 0] and rigid_lo[b, 1] <= gy <= rigid_hi[b, 1]:
            active[nact] = b
            nact += 1
    coarse = step > 1
    kz = gz // step if coarse else 0
    ky = gy // step if coarse else 0
    tz = _axis_t(gz, kz, step, ofull[0]) if coarse else 0.0
    ty = _axis_t(gy, ky, step, ofull[1]) if coarse else 0.0
    kz -= koff[0]
    ky -= koff[1]
    have = False
    warm = False  # coarse cells: the previous voxel of the row has a pre-image xw (interpolated start xwi)
    warm_step = False  # and it was not in a mixed cell (so xwi is its interpolated start)
    xw = np.empty(3)
    xwi = np.empty(3)
    kx_cur = -1
    cls = _CELL_EMPTY
    for xi in range(bx):
        gx = xi + ooff[2]
        y0, y1, y2 = _affine(opm, gx, gy, gz)
        # bone priority
        done = False
        near_bone = False
        for a in range(nact):
            b = active[a]
            if gx < rigid_lo[b, 2] or gx > rigid_hi[b, 2]:
                continue
            x[0], x[1], x[2] = _affine(inv[b], y0, y1, y2)
            there, jx0, jy0, jz0, jx1, jy1, jz1, fx, fy, fz = _weight_cell(x[0], x[1], x[2], wpi, wfull, wlay,
                                                                           winterp)
            if not there:
                continue
            if _unloaded(onehot, jx0, jy0, jz0, jx1, jy1, jz1):
                continue  # a tile without weight of b (else it would have been read): not b's bone
            # a bone voxel moves rigidly out to its faces: the weight voxel nearest T_b^-1 y
            nearest_code = onehot[(jz1 if fz >= 0.5 else jz0) + (jy1 if fy >= 0.5 else jy0)
                                  + (jx1 if fx >= 0.5 else jx0)]
            if nearest_code != b + 1:
                if not near_bone and _touches_bone(onehot, jx0, jy0, jz0, jx1, jy1, jz1, b):
                    near_bone = True  # the bone's surface layer: solved below if no bone holds it
                    xr[0], xr[1], xr[2] = x[0], x[1], x[2]
                continue
            val, inside, ms = _sample(rest, rlay, rfull, rpi, x[0], x[1], x[2], nearest, default)
            if ms:
                _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
                done = True
                break
            if inside:
                _set(out, status, residual, z, y, xi, val, _VALID, 0.0)
                if use_body:
                    settled[xi] = True
                done = True
                break
        if not done and near_bone:
            # a rigid pre-image in a cell at the surface of bone b: the blend there is nearly
            # T_b, so the fixed point from T_b^-1 y finds the pre-image next to the bone, which
            # wins over a fold's other pre-images as the bone's interior does
            rn, ms = _solve(y0, y1, y2, xr, xs, pout, iterations, tol, wpi, wfull, wlay, widx, wval,
                            onehot, wanted, field, fwd, dq, blend, winterp, acc, touched, m)
            if ms:
                _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
                done = True
            elif rn <= tol:
                val, inside, ms = _sample(rest, rlay, rfull, rpi, xs[0], xs[1], xs[2], nearest, default)
                if ms:
                    _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
                    done = True
                elif inside:
                    _set(out, status, residual, z, y, xi, val, _VALID, rn)
                    if use_body:
                        settled[xi] = True
                    done = True
        if done:
            have = warm = False
            continue
        use_warm = warm and gx % seg != 0  # warm starts restart with each segment, as the nodes do
        warm = False
        if not coarse:
            if gx % seg == 0:
                have = False
            best, miss, _ = _preimage(y0, y1, y2, have, xst, xs, False, pout, iterations, tol, max_res,
                                      wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd, inv, dq, lo,
                                      hi, presence, ptile, blend, winterp, acc, touched, m, x, xb)
            have = False
        else:
            kxg = gx // step
            kx = kxg - koff[2]
            tx = _axis_t(gx, kxg, step, ofull[2])
            if kx != kx_cur:
                kx_cur = kx
                cls = cells[kz, ky, kx]
                # the cell row's two ends, bilinear in (ty, tz)
                for i in range(3):
                    xa[i] = 0.0
                    xe[i] = 0.0
                for corner in range(4):
                    dz, dy = (corner >> 1) & 1, corner & 1
                    c = (tz if dz else 1.0 - tz) * (ty if dy else 1.0 - ty)
                    for i in range(3):
                        xa[i] += c * nodes_x[kz + dz, ky + dy, kx, i]
                        xe[i] += c * nodes_x[kz + dz, ky + dy, kx + 1, i]
            if cls == _CELL_EMPTY:
                _set(out, status, residual, z, y, xi, default, _INVALID, np.nan)
                continue
            for i in range(3):
                xst[i] = xa[i] + tx * (xe[i] - xa[i])
            if cls == _CELL_INTERPOLATE:
                val, inside, ms = _sample(rest, rlay, rfull, rpi, xst[0], xst[1], xst[2], nearest,
                                          default)
                if ms:
                    _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
                    continue
                rn = np.nan
                if want_residual:
                    rn = _residual_at(xst[0], xst[1], xst[2], y0, y1, y2, pout, wpi, wfull, wlay,
                                      widx, wval, onehot, field, fwd, dq, blend, winterp, acc,
                                      touched, m)
                if inside:
                    _set(out, status, residual, z, y, xi, val, _VALID, rn)
                    if use_body:
                        settled[xi] = _in_body(body, rlay, rfull, rpi, xst[0], xst[1], xst[2]) == 1
                    warm = warm_step = True
                    for i in range(3):
                        xw[i] = xwi[i] = xst[i]
                else:
                    _set(out, status, residual, z, y, xi, default, _INVALID, rn)
                continue
            if cls == _CELL_SOLVE:
                # from the previous voxel's pre-image moved by the interpolation's step (one voxel
                # away, where the interpolated start is not accurate), then from the interpolated
                # start, then the bones' starts
                best = np.inf
                miss = False
                if use_warm:
                    for i in range(3):  # (a pre-image from a mixed cell has no interpolated start)
                        x[i] = xw[i] + (xst[i] - xwi[i] if warm_step else 0.0)
                    best, miss = _solve(y0, y1, y2, x, xs, pout, iterations, _CELL_FACTOR * tol, wpi,
                                        wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp,
                                        acc, touched, m)
                if not miss and best > _CELL_FACTOR * tol:
                    x[0], x[1], x[2] = xst[0], xst[1], xst[2]
                    rn, miss = _solve(y0, y1, y2, x, xb, pout, iterations, _CELL_FACTOR * tol, wpi,
                                      wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp,
                                      acc, touched, m)
                    if rn < best:
                        best = rn
                        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
                if not miss and best > _CELL_FACTOR * tol:
                    rn, miss, _ = _preimage(y0, y1, y2, False, xst, xb, False, pout, iterations, tol,
                                            max_res, wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd,
                                            inv, dq, lo, hi, presence, ptile, blend, winterp, acc, touched, m, x, xc)
                    if rn < best:
                        best = rn
                        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
            else:  # mixed: from the previous voxel's pre-image, then the valid nodes', the nearest first
                for corner in range(8):
                    dz, dy, dx = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
                    if nodes_s[kz + dz, ky + dy, kx + dx] == _VALID:
                        corner_w[corner] = ((tz if dz else 1.0 - tz) * (ty if dy else 1.0 - ty)
                                            * (tx if dx else 1.0 - tx))
                    else:
                        corner_w[corner] = -1.0
                best = np.inf
                miss = False
                if use_warm:
                    x[0], x[1], x[2] = xw[0], xw[1], xw[2]
                    best, miss = _solve(y0, y1, y2, x, xs, pout, iterations, _CELL_FACTOR * tol, wpi,
                                        wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp,
                                        acc, touched, m)
                for _ in range(0 if miss or best <= _CELL_FACTOR * tol else _MIXED_STARTS):
                    pick = 0
                    for corner in range(1, 8):
                        if corner_w[corner] > corner_w[pick]:
                            pick = corner
                    if corner_w[pick] < 0.0:
                        break
                    corner_w[pick] = -1.0
                    dz, dy, dx = (pick >> 2) & 1, (pick >> 1) & 1, pick & 1
                    for i in range(3):
                        x[i] = nodes_x[kz + dz, ky + dy, kx + dx, i]
                    rn, ms = _solve(y0, y1, y2, x, xb, pout, iterations, _CELL_FACTOR * tol, wpi,
                                    wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp,
                                    acc, touched, m)
                    if ms:
                        miss = True
                        break
                    if rn < best:
                        best = rn
                        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
                    if best <= _CELL_FACTOR * tol:
                        break
        if not miss and winterp == 0 and max_res < best <= _NEWTON_FROM:  # (tested here: a call costs)
            best, miss = _rescue(y0, y1, y2, best, xs, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, max_res,
                                 wpi, wfull, wlay, widx, wval, onehot, wanted, field, fwd, dq, blend, winterp, acc,
                                 touched, m, scratch)
        if miss:
            _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
            continue
        rn = best if best < np.inf else np.nan
        if best <= max_res:
            val, inside, ms = _sample(rest, rlay, rfull, rpi, xs[0], xs[1], xs[2], nearest, default)
            if ms:
                _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
                continue
            if inside:
                _set(out, status, residual, z, y, xi, val, _VALID, rn)
                if use_body:
                    settled[xi] = _in_body(body, rlay, rfull, rpi, xs[0], xs[1], xs[2]) == 1
                if not coarse:
                    have = True
                    xst[0], xst[1], xst[2] = xs[0], xs[1], xs[2]
                else:
                    warm = True
                    warm_step = cls != _CELL_MIXED
                    for i in range(3):
                        xw[i] = xs[i]
                        xwi[i] = xst[i]
                continue
        _set(out, status, residual, z, y, xi, default, _INVALID, rn)
    if not use_body:
        return
    # body priority: the voxels whose pre-image (if any) is not in the body, in cells one of
    # whose nodes has a pre-image in the body (the nodes searched for one)
    for xi in range(bx):
        if settled[xi] or status[z, y, xi] == _MISS:
            continue
        gx = xi + ooff[2]
        if coarse:
            kx = gx // step - koff[2]
            near = False
            for corner in range(8):
                if nodes_b[kz + ((corner >> 2) & 1), ky + ((corner >> 1) & 1), kx + (corner & 1)]:
                    near = True
            if not near:
                continue
        y0, y1, y2 = _affine(opm, gx, gy, gz)
        code, rn = _body_preimage(y0, y1, y2, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, wpi,
                                  wfull, wlay, widx, wval, onehot, wanted, field, fwd, inv, dq, lo, hi, presence,
                                  ptile, blend, winterp, acc, touched, m)
        if code == 2:
            _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
        elif code == 1:
            val, inside, ms = _sample(rest, rlay, rfull, rpi, xb[0], xb[1], xb[2], nearest, default)
            if ms:
                _set(out, status, residual, z, y, xi, default, _MISS, np.nan)
            elif inside:
                _set(out, status, residual, z, y, xi, val, _VALID, rn)


def _run_blocks(out, status, residual, ooff, ofull, opm, pout, rest, body, rlay, rfull, rpi, widx, wval,
                onehot, wanted, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo,
                rigid_hi, blend, winterp, nearest, iterations, tol, max_res, default, seg, step, nodes_x, nodes_s,
                cells, koff, want_residual):
    """Nodes, then cells, then voxel rows of an output block, each stage over rows.

    ``wanted`` (uint8, one flag per tile of the weights' tile-major layout, or empty when every
    tile is loaded) gets the tiles whose absence made a voxel or node a miss."""
    nodes_b = np.zeros(nodes_s.shape, np.bool_)
    if step > 1:
        seg_nodes = max(seg // step, 1)
        for task in prange(nodes_s.shape[0] * nodes_s.shape[1]):
            # np.int64: the parallel kernel types a prange index as uint64, and the callee would be
            # compiled once more for it
            _node_row(np.int64(task), nodes_x, nodes_s, nodes_b, koff, step, seg_nodes, ofull, opm, pout, body, rlay,
                      rfull, rpi, widx, wval, onehot, wanted, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence,
                      ptile, blend, winterp, iterations, tol, max_res)
        for task in prange(cells.shape[0] * cells.shape[1]):
            _cell_row(np.int64(task), cells, nodes_x, nodes_s, koff, step, ofull, opm, pout, widx, wval, onehot,
                      field, wlay, wfull, wpi, ptile, fwd, dq, blend, winterp, tol)
    for task in prange(out.shape[0] * out.shape[1]):
        _voxel_row(np.int64(task), out, status, residual, ooff, ofull, opm, pout, rest, body, rlay, rfull, rpi, widx,
                   wval, onehot, wanted, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo,
                   rigid_hi, blend, winterp, nearest, iterations, tol, max_res, default, seg, step, nodes_x,
                   nodes_s, nodes_b, cells, koff, want_residual)

def _parallel_and_serial(func: Any) -> tuple[Any, Any]:
    """``func`` compiled twice: ``parallel=True`` (its ``prange`` loops over numba's threads, in
    memory) and serial without the GIL (one chunked block per dask task, dask's threads running the
    blocks in parallel).

    numba's on-disk cache names a function's entries by its qualified name and keys them by its
    bytecode and signature, not by its options (numba issue 6845): the two variants of one
    function would load each other's machine code.  The serial one is therefore compiled from a
    copy of ``func`` under its own name (``<name>_serial``).

    ``func``'s ``prange`` loops should call their bodies, functions of their own, with the index
    cast to ``np.int64``: the parallel variant types a ``prange`` index as ``uint64``, and a body
    called with it would be compiled a second time, for that variant alone."""
    serial = types.FunctionType(func.__code__, func.__globals__, func.__name__ + "_serial", func.__defaults__,
                                func.__closure__)
    serial.__qualname__ = func.__qualname__ + "_serial"
    serial.__doc__ = func.__doc__
    return (njit(parallel=True, fastmath=False, cache=True)(func),
            njit(fastmath=False, cache=True, nogil=True)(serial))


_run_parallel, _run_serial = _parallel_and_serial(_run_blocks)
