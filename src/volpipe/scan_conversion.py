"""The numba kernels of the volume SSD by scan conversion (:mod:`volpipe.deform`, ``method="scan"``).

The rest (weight) grid is cut into coarse cells of ``step`` voxels, each cell into the 6 Kuhn
tetrahedra that share its main diagonal (a triangulation that is conforming across cells, and
across cells refined by halving).  The cells' corners are mapped forward exactly, ``y = M(x) x``
with the blend of the voxel's own weights; inside a tetrahedron the map is taken to be affine,
so that its inverse is affine too and every output voxel inside a posed tetrahedron gets its
pre-image by scan conversion: row by row, with the tetrahedron's barycentric coordinates
(no iteration, no starting guess, and no crack between neighbouring tetrahedra, which share
their posed faces).

How far the affine map may be trusted is measured per cell: at its centre and face centres
(voxels, where the blend is exact) the forward map is compared with the piecewise-affine one.

* **Linear** cells (error at most ``3 * tolerance``): the scan-converted pre-image is kept.
* **Polished** cells (error up to ``max_residual``) in or at the body: every voxel's
  scan-converted pre-image starts the skinning-aware iteration ``x <- x + A (y - M(x) x)``
  (``A`` the tetrahedron's inverse, a chord Newton method that, unlike the plain fixed point
  ``x <- M(x)^-1 y``, also converges where tissue is stretched), until the residual is below
  ``tolerance`` (in the air: ``0.8 * max_residual``); where it ends above ``max_residual``,
  :mod:`volpipe.preimage`'s damped Newton tries next from the affine pre-image, and a voxel
  whose residual stays above ``max_residual`` gets no pre-image from that tetrahedron.
* **Fine** cells (error above ``max_residual``) in or at the body: cut into two sub-cells along
  each axis whose corners are mapped exactly (the corners on a face shared with a cell that is
  not cut keep that face's affine map, so that no crack opens there); a sub-cell whose own
  error is above ``3 * tolerance``, or whose weights do not hold the same bones throughout
  (see below), is polished.
* Cells wholly in the **air** (with a body mask) whose error is below ``0.5 * max_residual``
  are kept linear (the interpolation error between the test voxels can reach about 1.6 times
  the largest found at them); those up to ``0.8 * max_residual`` are polished, as are those
  whose weights do not hold the same bones throughout (weights kept to the top k bones: a bone
  that enters or leaves them bends the blend within a voxel, between the test voxels);
  the others give no pre-image (air holds no anatomy; the SSD's valid mask says so).  (The
  factors are :mod:`volpipe.deform`'s ``_SCAN_LINEAR``, ``_SCAN_AIR_KEPT``, ``_SCAN_AIR`` and
  ``_SCAN_SPLIT``.)

A linear cell whose 8 posed corners one affine map (their least-squares fit) meets within
``_SCAN_AFFINE`` of the error its plan still allows it (:func:`volpipe.deform._affine_budget`),
and whose 6 tetrahedra all keep the cell's orientation, is scanned as one region by that map
(:func:`_cell_region`): each point of a tetrahedron is a convex combination of the corners, so the
map strays from the tetrahedra's by no more than it does at the corners, and the region is taken
that much wider, so that no voxel a tetrahedron would cover is missed.  A voxel of that margin
yields to any tetrahedron or cell of its class that holds it in its own region, and where none
does (beside a cell that gives no pre-images, or where a polish failed) takes the pre-image only
when it is within ``max_residual`` of the blend (measured: a neighbour's blend may bend much
more).  One region of a few rows instead of six thin ones: in a cell of 4 voxels a
tetrahedron's rows hold about one voxel each.

Where the blended map folds, a voxel is covered by several posed tetrahedra.  The pre-image with
the highest priority wins: bone (a cell whose corners and test voxels are one-hot of one bone,
or a rigid pre-image ``T_b^-1 y`` whose nearest weight voxel is one-hot of bone b, for the one
or two bones met in the cell: a bone voxel moves rigidly out to its faces), then body, then
air; on a tie, a tetrahedron that keeps its orientation wins over one turned inside out (the
fold's middle layer), then the first.  The output is cut into slabs of ``_SLAB`` planes, scan
converted in parallel, each slab going through the cells in one fixed order, so that the result
does not depend on the threads.

They live in their own module, as :mod:`volpipe.preimage`'s do, so that numba's on-disk cache of
them survives changes to the Python code around them; the blend, sampling, body and residual
helpers are :mod:`volpipe.preimage`'s.

Two rules keep the voxel loops fast (measured on the benchmark hand, ``benchmarks/ssd.py``): the
bodies of the parallel loops (a slab, a plane of cells, a fine cell) are compiled without numba's
reference counting, their scratch allocated by the loop that calls them, since the counting
costs an atomic operation for every array taken out of a tuple at every voxel; and every helper
called per voxel is inlined, since a call that passes a dozen arrays costs about 0.25 us, three
times the blend it evaluates.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from volpipe.preimage import (
    _affine,
    _blend_matrix,
    _blend_scratch,
    _dense_box,
    _eval_blend,
    _in_body,
    _newton,
    _one_hot_bone,
    _output_norm,
    _parallel_and_serial,
    _residual_at,
    _sample_dense,
    _sample_index,
)

# cell classes of the body mask
_AIR, _BODY, _MIXED = 0, 1, 2
# cell plans
_LINEAR, _POLISH, _FINE, _SKIP = 0, 1, 2, 3
# priority levels (x 4, + 2 for a tetrahedron or cell that keeps its orientation, + 1 for a voxel in
# its own region, not in the margin a whole cell is widened by)
_LEVEL_AIR, _LEVEL_BODY, _LEVEL_BONE = 1, 2, 3
_SLAB = 16  # output planes per parallel task
_EPS = 1e-7  # barycentric slack: a voxel on a shared face belongs to both tetrahedra
_ROW_SLACK = 1e-3  # output voxels: rows just outside a tetrahedron's section are still tried
_EMPTY_U8 = np.zeros(0, np.uint8)
_EMPTY_FIELD = np.zeros((0, 12), np.float32)


@njit(fastmath=False, cache=True, inline="always")
def _forward_point(x0, x1, x2, oti, wpi, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m):
    """Output-grid continuous index (x, y, z) of physical rest point x under the blend at x."""
    _eval_blend(x0, x1, x2, wpi, wfull, wlay, widx, wval, _EMPTY_U8, _EMPTY_FIELD, fwd, dq, blend, 0, acc,
                touched, m)
    return _affine(oti, m[0] * x0 + m[1] * x1 + m[2] * x2 + m[3], m[4] * x0 + m[5] * x1 + m[6] * x2 + m[7],
                   m[8] * x0 + m[9] * x1 + m[10] * x2 + m[11])


@njit(fastmath=False, cache=True, inline="always")
def _outer(g, n):
    """Where weight voxel ``g`` of an axis of ``n`` voxels stands: the outermost voxel centres move
    out by half a voxel to the grid's faces, where the weights are still theirs (trilinear
    interpolation clamps there), so that the cells cover the half voxel beyond the outermost
    centres, which the fixed point also takes pre-images in."""
    if g == 0:
        return -0.5
    if g == n - 1:
        return n - 0.5
    return float(g)


@njit(fastmath=False, cache=True, inline="always")
def _local(g, lo, hi, n):
    """Local coordinate in [0, 1] of voxel ``g`` between voxels ``lo`` and ``hi`` of an axis of ``n``."""
    a = _outer(lo, n)
    return (_outer(g, n) - a) / (_outer(hi, n) - a)


@njit(fastmath=False, cache=True, inline="always")
def _forward_voxel(gx, gy, gz, oti, wtp, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m):
    """Output-grid continuous index (x, y, z) of weight voxel (gz, gy, gx) (where it stands: see
    :func:`_outer`) under its own blend."""
    e = wlay.z[gz] + wlay.y[gy] + wlay.x[gx]
    nt = 0
    for s in range(widx.shape[1]):
        wv = wval[e, s]
        if wv > 0.0:
            b = widx[e, s]
            if acc[b] == 0.0:
                touched[nt] = b
                nt += 1
            acc[b] += wv
    _blend_matrix(acc, touched, nt, widx[e, 0], fwd, dq, blend, m)
    x0, x1, x2 = _affine(wtp, _outer(gx, wfull[2]), _outer(gy, wfull[1]), _outer(gz, wfull[0]))
    return _affine(oti, m[0] * x0 + m[1] * x1 + m[2] * x2 + m[3], m[4] * x0 + m[5] * x1 + m[6] * x2 + m[7],
                   m[8] * x0 + m[9] * x1 + m[10] * x2 + m[11])


@njit(fastmath=False, cache=True, inline="always")
def _voxel_bone(widx, wval, wlay, gz, gy, gx):
    """The one-hot bone of weight voxel (gz, gy, gx), or -1."""
    e = wlay.z[gz] + wlay.y[gy] + wlay.x[gx]
    return _one_hot_bone(widx[e], wval[e])


@njit(fastmath=False, cache=True, inline="always")
def _kuhn(corner, t0, t1, t2):
    """The piecewise-affine (Kuhn) interpolation of corner[dz, dy, dx, :] at local (x, y, z) in
    [0, 1]^3: the tetrahedron is the one whose axis order sorts the local coordinates."""
    a0, a1 = 0, 1
    v0, v1, v2 = t0, t1, t2
    a2 = 2
    if v1 > v0:
        v0, v1 = v1, v0
        a0, a1 = a1, a0
    if v2 > v1:
        v1, v2 = v2, v1
        a1, a2 = a2, a1
        if v1 > v0:
            v0, v1 = v1, v0
            a0, a1 = a1, a0
    dx1, dy1, dz1 = int(a0 == 0), int(a0 == 1), int(a0 == 2)
    dx2, dy2, dz2 = dx1 + int(a1 == 0), dy1 + int(a1 == 1), dz1 + int(a1 == 2)
    c0, c1, c2, c3 = 1.0 - v0, v0 - v1, v1 - v2, v2
    return (c0 * corner[0, 0, 0, 0] + c1 * corner[dz1, dy1, dx1, 0] + c2 * corner[dz2, dy2, dx2, 0]
            + c3 * corner[1, 1, 1, 0],
            c0 * corner[0, 0, 0, 1] + c1 * corner[dz1, dy1, dx1, 1] + c2 * corner[dz2, dy2, dx2, 1]
            + c3 * corner[1, 1, 1, 1],
            c0 * corner[0, 0, 0, 2] + c1 * corner[dz1, dy1, dx1, 2] + c2 * corner[dz2, dy2, dx2, 2]
            + c3 * corner[1, 1, 1, 2])


@njit(fastmath=False, cache=True, inline="always")
def _tet_corners(t):
    """(dx, dy, dz) of the 4 corners of Kuhn tetrahedron t (0..5: the axis orders) as a tuple of 12."""
    a0 = (0, 0, 1, 1, 2, 2)[t]
    a1 = (1, 2, 0, 2, 0, 1)[t]
    return (0, 0, 0,
            int(a0 == 0), int(a0 == 1), int(a0 == 2),
            int(a0 == 0) + int(a1 == 0), int(a0 == 1) + int(a1 == 1), int(a0 == 2) + int(a1 == 2),
            1, 1, 1)


@njit(fastmath=False, cache=True, inline="always")
def _meet_bone(b, first, same, ba, bb):
    """A cell's bones after meeting one-hot bone ``b`` (or -1) at a corner or test voxel: whether
    all it met so far are one-hot of ``first``, and the first two distinct bones met."""
    if b != first:
        same = False
    if b >= 0:
        if ba < 0:
            ba = b
        elif b != ba and bb < 0:
            bb = b
    return same, ba, bb


@njit(fastmath=False, cache=True, inline="always")
def _lattice_voxel(k, on_node, step, n):
    """Along one axis of ``n`` voxels: node k (voxel ``min(k * step, n - 1)``) when ``on_node``,
    else the middle voxel of cell k."""
    if on_node:
        return min(k * step, n - 1)
    return k * step + (min(k * step + step, n - 1) - k * step) // 2


@njit(fastmath=False, cache=True, inline="always")
def _near_active(active, kz, ky, kx, on_node):
    """Whether lattice point (kz, ky, kx) (:func:`_lattice`) belongs to an active cell: a node to
    any of the cells that share it, a face's test voxel to either cell beside it."""
    cz, cy, cx = active.shape
    for dz in range(2 if on_node[0] else 1):
        for dy in range(2 if on_node[1] else 1):
            for dx in range(2 if on_node[2] else 1):
                a, b, c = kz - dz, ky - dy, kx - dx
                if 0 <= a < cz and 0 <= b < cy and 0 <= c < cx and active[a, b, c]:
                    return True
    return False


def _lattice_planes(on_node, step, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, c0, active):
    """Posed output index (x, y, z) and one-hot bone (or -1) of a lattice of weight voxels, each
    mapped by its own blend: along axis z, y, x (``on_node``: three flags) the coarse nodes, or
    the middles of the cells.  All three on nodes: the cells' corners; one: the test voxels of
    the faces normal to that axis, each the test of both cells that share it.

    The lattice is that of the box of cells ``active.shape`` from cell ``c0`` (zyx); the points
    of no active cell are not mapped (NaN, bone -1)."""
    cz, cy, cx = active.shape
    fz, fy, fx = cz + on_node[0], cy + on_node[1], cx + on_node[2]
    images = np.empty((fz, fy, fx, 3))
    bones = np.empty((fz, fy, fx), np.int16)
    for kz in prange(fz):
        # np.int64: the parallel kernel types a prange index as uint64, and the callee would be
        # compiled once more for it
        acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
        _lattice_plane(np.int64(kz), on_node, step, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, c0, active,
                       images, bones, (acc, touched, m))
    return images, bones


@njit(fastmath=False, cache=True, _nrt=False)
def _lattice_plane(kz, on_node, step, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, c0, active, images, bones,
                   scratch):
    """Plane ``kz`` of :func:`_lattice_planes` (a function of its own, which the parallel and
    serial kernels share: it compiles once), with the blend's ``scratch`` (:func:`_blend_scratch`),
    without reference counting (:func:`_scan_slab`)."""
    fy, fx = images.shape[1], images.shape[2]
    acc, touched, m = scratch
    gz = _lattice_voxel(c0[0] + kz, on_node[0], step, wfull[0])
    for ky in range(fy):
        gy = _lattice_voxel(c0[1] + ky, on_node[1], step, wfull[1])
        for kx in range(fx):
            if not _near_active(active, kz, ky, kx, on_node):
                images[kz, ky, kx, 0] = images[kz, ky, kx, 1] = images[kz, ky, kx, 2] = np.nan
                bones[kz, ky, kx] = -1
                continue
            gx = _lattice_voxel(c0[2] + kx, on_node[2], step, wfull[2])
            a, b, c = _forward_voxel(gx, gy, gz, oti, wtp, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m)
            images[kz, ky, kx, 0] = a
            images[kz, ky, kx, 1] = b
            images[kz, ky, kx, 2] = c
            bones[kz, ky, kx] = _voxel_bone(widx, wval, wlay, gz, gy, gx)


@njit(fastmath=False, cache=True, inline="always")
def _test_gap(corner, a, b, c, gx, gy, gz, x0, y0, z0, ex, ey, ez, wfull):
    """The gap between test voxel (gz, gy, gx)'s posed index (a, b, c) and the cell's
    piecewise-affine map there (the cell spans voxels [x0, x0 + ex] and so on)."""
    r0, r1, r2 = _kuhn(corner, _local(gx, x0, x0 + ex, wfull[2]), _local(gy, y0, y0 + ey, wfull[1]),
                       _local(gz, z0, z0 + ez, wfull[0]))
    return math.sqrt((a - r0) ** 2 + (b - r1) ** 2 + (c - r2) ** 2)


@njit(fastmath=False, cache=True, inline="always")
def _support_bits(bits, widx, wval, wlay, z0, nz, y0, ny, x0, nx):
    """Into ``bits`` (at least ``nz`` x ``ny`` x ``nx``), per weight voxel of the box of that many
    voxels from (z0, y0, x0): the bones with a non-zero weight as bits (bone index modulo 64)."""
    for a in range(nz):
        for b in range(ny):
            row = wlay.z[z0 + a] + wlay.y[y0 + b]
            for c in range(nx):
                e = row + wlay.x[x0 + c]
                v = np.uint64(0)
                for s in range(widx.shape[1]):
                    v |= np.uint64(wval[e, s] > 0.0) << np.uint64(widx[e, s] & 63)
                bits[a, b, c] = v


@njit(fastmath=False, cache=True, inline="always")
def _support_changes(bits, z0, y0, x0, ez, ey, ex):
    """Whether the bones with a non-zero weight (``bits``: :func:`_support_bits`) differ among the
    voxels [z0, z0 + ez] x [y0, y0 + ey] x [x0, x0 + ex] of the bits' box.

    Where the weights are kept to the top k bones, a bone that enters or leaves them bends the
    blend within a voxel, which a cell's test voxels may not see (often in a band a voxel or two
    wide, where three bones weigh about the same).  A change between two bones whose indices are
    64 apart goes unseen."""
    union = np.uint64(0)
    common = ~np.uint64(0)
    for a in range(z0, z0 + ez + 1):
        for b in range(y0, y0 + ey + 1):
            for c in range(x0, x0 + ex + 1):
                union |= bits[a, b, c]
                common &= bits[a, b, c]
    return union != common


def _cell_planes(step, images, bones, faces, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, body, rlay, rfull, rpi,
                 same_grid, c0, active):
    """Per coarse cell: the largest gap between the forward map and the piecewise-affine one at the
    cell's centre and face centres (output voxels; ``faces``: :func:`_lattice`'s images and bones
    of the faces normal to z, y and x); its rigid bone (corners and test voxels one-hot of one
    bone) or -1; up to two one-hot bones met there (or -1); its class of the body mask
    (:data:`_BODY` for every cell without one); and, for a cell wholly in the air, whether the
    bones with a non-zero weight change within it (:func:`_support_changes`).

    The cells are those of the box ``active.shape`` from cell ``c0`` (zyx), as in
    :func:`_lattice_planes`; an inactive cell is left as it starts (no error, body class)."""
    cz, cy, cx = active.shape
    err = np.zeros((cz, cy, cx), np.float32)
    rigid = np.full((cz, cy, cx), -1, np.int16)
    bone_a = np.full((cz, cy, cx), -1, np.int16)
    bone_b = np.full((cz, cy, cx), -1, np.int16)
    klass = np.full((cz, cy, cx), _BODY, np.uint8)
    changes = np.zeros((cz, cy, cx), np.bool_)
    # the weights' voxels along y and x of the box, for the support bits of a plane of cells
    ny = min((c0[1] + cy) * step, wfull[1] - 1) - c0[1] * step + 1
    nx = min((c0[2] + cx) * step, wfull[2] - 1) - c0[2] * step + 1
    for kz in prange(cz):
        acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
        scratch = (acc, touched, m, np.empty((2, 2, 2, 3)), np.empty((step + 1, ny, nx), np.uint64))
        _cell_plane(np.int64(kz), step, images, bones, faces, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, body,
                    rlay, rfull, rpi, same_grid, c0, active, err, rigid, bone_a, bone_b, klass, changes, scratch)
    return err, rigid, bone_a, bone_b, klass, changes


@njit(fastmath=False, cache=True, _nrt=False)
def _cell_plane(kz, step, images, bones, faces, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, body, rlay, rfull,
                rpi, same_grid, c0, active, err, rigid, bone_a, bone_b, klass, changes, scratch):
    """Plane ``kz`` of :func:`_cell_planes` (a function of its own, which the parallel and serial
    kernels share: it compiles once), with ``scratch`` (the blend's, a cell's corners (2, 2, 2, 3)
    and the support bits of a plane of cells), without reference counting (:func:`_scan_slab`)."""
    zim, zbo, yim, ybo, xim, xbo = faces
    cy, cx = active.shape[1], active.shape[2]
    ys, xs = c0[1] * step, c0[2] * step  # the box's first voxels along y and x
    with_body = body.shape[0] > 0
    acc, touched, m, corner, bits = scratch
    z0 = (c0[0] + kz) * step
    ez = min(z0 + step, wfull[0] - 1) - z0
    # the bones weighted at each voxel of this plane of cells (only air cells, known with a
    # body mask, are checked); the bits' scratch spans the box's voxels along y and x
    _support_bits(bits, widx, wval, wlay, z0, ez + 1 if with_body else 0, ys, bits.shape[1], xs, bits.shape[2])
    for ky in range(cy):
        y0 = (c0[1] + ky) * step
        ey = min(y0 + step, wfull[1] - 1) - y0
        for kx in range(cx):
            if not active[kz, ky, kx]:
                continue
            x0 = (c0[2] + kx) * step
            ex = min(x0 + step, wfull[2] - 1) - x0
            first = bones[kz, ky, kx]
            same = first >= 0
            ba = first
            bb = -1
            for dz in range(2):
                for dy in range(2):
                    for dx in range(2):
                        for i in range(3):
                            corner[dz, dy, dx, i] = images[kz + dz, ky + dy, kx + dx, i]
                        same, ba, bb = _meet_bone(bones[kz + dz, ky + dy, kx + dx], first, same, ba, bb)
            hx, hy, hz = x0 + ex // 2, y0 + ey // 2, z0 + ez // 2
            # the centre, then the faces at x0, x0 + ex, y0, y0 + ey, z0, z0 + ez
            a, b_, c = _forward_voxel(hx, hy, hz, oti, wtp, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m)
            e = _test_gap(corner, a, b_, c, hx, hy, hz, x0, y0, z0, ex, ey, ez, wfull)
            same, ba, bb = _meet_bone(_voxel_bone(widx, wval, wlay, hz, hy, hx), first, same, ba, bb)
            for d in range(2):
                e = max(e, _test_gap(corner, xim[kz, ky, kx + d, 0], xim[kz, ky, kx + d, 1], xim[kz, ky, kx + d, 2],
                                     x0 + d * ex, hy, hz, x0, y0, z0, ex, ey, ez, wfull))
                same, ba, bb = _meet_bone(xbo[kz, ky, kx + d], first, same, ba, bb)
            for d in range(2):
                e = max(e, _test_gap(corner, yim[kz, ky + d, kx, 0], yim[kz, ky + d, kx, 1], yim[kz, ky + d, kx, 2],
                                     hx, y0 + d * ey, hz, x0, y0, z0, ex, ey, ez, wfull))
                same, ba, bb = _meet_bone(ybo[kz, ky + d, kx], first, same, ba, bb)
            for d in range(2):
                e = max(e, _test_gap(corner, zim[kz + d, ky, kx, 0], zim[kz + d, ky, kx, 1], zim[kz + d, ky, kx, 2],
                                     hx, hy, z0 + d * ez, x0, y0, z0, ex, ey, ez, wfull))
                same, ba, bb = _meet_bone(zbo[kz + d, ky, kx], first, same, ba, bb)
            err[kz, ky, kx] = e
            if same:
                rigid[kz, ky, kx] = first
            bone_a[kz, ky, kx] = ba
            bone_b[kz, ky, kx] = bb
            if with_body:
                inside = 0
                total = 0
                for gz in range(z0, z0 + ez + 1):
                    for gy in range(y0, y0 + ey + 1):
                        if same_grid:  # the weights' voxels, in the rest box of rlay
                            row = rlay.z[gz - rlay.offset[0]] + rlay.y[gy - rlay.offset[1]]
                            for gx in range(x0, x0 + ex + 1):
                                inside += body[row + rlay.x[gx - rlay.offset[2]]] != 0
                        else:
                            for gx in range(x0, x0 + ex + 1):
                                p0, p1, p2 = _affine(wtp, gx, gy, gz)
                                inside += _in_body(body, rlay, rfull, rpi, p0, p1, p2) == 1
                        total += ex + 1
                klass[kz, ky, kx] = _AIR if inside == 0 else (_BODY if inside == total else _MIXED)
                if inside == 0 and not same:
                    changes[kz, ky, kx] = _support_changes(bits, 0, y0 - ys, x0 - xs, ez, ey, ex)


def _fine_corners(step, fine_step, plan, fine_cells, images, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, c0):
    """Posed output index of the corners of the sub-cells of ``fine_step`` voxels of each fine
    cell (``fine_cells``: (F, 3) zyx; sub-cell corner i of an axis at voxel offset
    ``min(i * fine_step, edge)``): mapped exactly, except on a face, edge or corner shared with a
    cell that is not fine, where they keep that cell's piecewise-affine map (so that no crack
    opens between the two); each sub-cell's affine error (F, n, n, n); and whether the bones with
    a non-zero weight change within it (:func:`_support_changes`; F, n, n, n).  ``plan`` and
    ``fine_cells`` are of the box of cells from cell ``c0`` (zyx)."""
    n = -(-step // fine_step)
    out = np.zeros((max(fine_cells.shape[0], 1), n + 1, n + 1, n + 1, 3))
    err = np.zeros((max(fine_cells.shape[0], 1), n, n, n), np.float32)
    changes = np.zeros((max(fine_cells.shape[0], 1), n, n, n), np.bool_)
    for t in prange(fine_cells.shape[0]):
        acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
        scratch = (acc, touched, m, np.empty((2, 2, 2, 3)), np.empty((step + 1, step + 1, step + 1), np.uint64))
        _fine_cell(np.int64(t), step, fine_step, plan, fine_cells, images, wfull, wtp, wlay, widx, wval, fwd, dq, blend,
                   oti, c0, out, err, changes, scratch)
    return out, err, changes


@njit(fastmath=False, cache=True, _nrt=False)
def _fine_cell(t, step, fine_step, plan, fine_cells, images, wfull, wtp, wlay, widx, wval, fwd, dq, blend, oti, c0,
               out, err, changes, scratch):
    """Fine cell ``t`` of :func:`_fine_corners` (a function of its own, which the parallel and serial
    kernels share: it compiles once), with ``scratch`` (the blend's, a cell's corners and its
    support bits (step + 1)^3), without reference counting (:func:`_scan_slab`)."""
    cz, cy, cx = plan.shape
    acc, touched, m, corner, bits = scratch
    kz, ky, kx = fine_cells[t, 0], fine_cells[t, 1], fine_cells[t, 2]
    z0, y0, x0 = (c0[0] + kz) * step, (c0[1] + ky) * step, (c0[2] + kx) * step
    ez = min(z0 + step, wfull[0] - 1) - z0
    ey = min(y0 + step, wfull[1] - 1) - y0
    ex = min(x0 + step, wfull[2] - 1) - x0
    for dz in range(2):
        for dy in range(2):
            for dx in range(2):
                for i in range(3):
                    corner[dz, dy, dx, i] = images[kz + dz, ky + dy, kx + dx, i]
    _support_bits(bits, widx, wval, wlay, z0, ez + 1, y0, ey + 1, x0, ex + 1)
    for k in range(-(-ez // fine_step) + 1):
        oz_ = min(k * fine_step, ez)
        for j in range(-(-ey // fine_step) + 1):
            oy_ = min(j * fine_step, ey)
            for i in range(-(-ex // fine_step) + 1):
                ox_ = min(i * fine_step, ex)
                shared = False
                for oz in range(-1 if oz_ == 0 else 0, (1 if oz_ == ez else 0) + 1):
                    for oy in range(-1 if oy_ == 0 else 0, (1 if oy_ == ey else 0) + 1):
                        for ox in range(-1 if ox_ == 0 else 0, (1 if ox_ == ex else 0) + 1):
                            nz_, ny_, nx_ = kz + oz, ky + oy, kx + ox
                            if (0 <= nz_ < cz and 0 <= ny_ < cy and 0 <= nx_ < cx
                                    and plan[nz_, ny_, nx_] != _FINE):
                                shared = True
                if shared:
                    a, b, c = _kuhn(corner, _local(x0 + ox_, x0, x0 + ex, wfull[2]),
                                    _local(y0 + oy_, y0, y0 + ey, wfull[1]), _local(z0 + oz_, z0, z0 + ez, wfull[0]))
                else:
                    a, b, c = _forward_voxel(x0 + ox_, y0 + oy_, z0 + oz_, oti, wtp, wfull, wlay, widx, wval, fwd, dq,
                                             blend, acc, touched, m)
                out[t, k, j, i, 0] = a
                out[t, k, j, i, 1] = b
                out[t, k, j, i, 2] = c
    # each sub-cell's affine error at its centre and face centres, as _cells measures a cell's
    for k in range(-(-ez // fine_step)):
        sz0, sz1 = k * fine_step, min((k + 1) * fine_step, ez)
        for j in range(-(-ey // fine_step)):
            sy0, sy1 = j * fine_step, min((j + 1) * fine_step, ey)
            for i in range(-(-ex // fine_step)):
                sx0, sx1 = i * fine_step, min((i + 1) * fine_step, ex)
                for dz in range(2):
                    for dy in range(2):
                        for dx in range(2):
                            for c in range(3):
                                corner[dz, dy, dx, c] = out[t, k + dz, j + dy, i + dx, c]
                hx, hy, hz = (sx0 + sx1) // 2, (sy0 + sy1) // 2, (sz0 + sz1) // 2
                e = 0.0
                for p in range(7):
                    px = sx0 if p == 1 else (sx1 if p == 2 else hx)
                    py = sy0 if p == 3 else (sy1 if p == 4 else hy)
                    pz = sz0 if p == 5 else (sz1 if p == 6 else hz)
                    a, b, c = _forward_voxel(x0 + px, y0 + py, z0 + pz, oti, wtp, wfull, wlay, widx, wval, fwd, dq,
                                             blend, acc, touched, m)
                    r0, r1, r2 = _kuhn(corner, _local(x0 + px, x0 + sx0, x0 + sx1, wfull[2]),
                                       _local(y0 + py, y0 + sy0, y0 + sy1, wfull[1]),
                                       _local(z0 + pz, z0 + sz0, z0 + sz1, wfull[0]))
                    e = max(e, math.sqrt((a - r0) ** 2 + (b - r1) ** 2 + (c - r2) ** 2))
                err[t, k, j, i] = e
                changes[t, k, j, i] = _support_changes(bits, sz0, sy0, sx0, sz1 - sz0, sy1 - sy0, sx1 - sx0)


@njit(fastmath=False, cache=True, inline="always")
def _nearest_bone(x0, x1, x2, wpi, wfull, wlay, widx, wval):
    """The one-hot bone of the weight voxel nearest physical x, or -1."""
    ux, uy, uz = _affine(wpi, x0, x1, x2)
    ix = min(max(int(math.floor(ux + 0.5)), 0), wfull[2] - 1)
    iy = min(max(int(math.floor(uy + 0.5)), 0), wfull[1] - 1)
    iz = min(max(int(math.floor(uz + 0.5)), 0), wfull[0] - 1)
    return _voxel_bone(widx, wval, wlay, iz, iy, ix)


@njit(fastmath=False, cache=True, inline="always")
def _snap_to_bone(x, y, z, w0, w1, w2, bone_a, bone_b, opm, inv, wpi, wfull, wlay, widx, wval):
    """Where output voxel (x, y, z) (whose scan-converted pre-image is physical w) has a rigid
    pre-image ``T_b^-1 y`` of bone ``bone_a`` or ``bone_b`` (the first of them): one whose
    nearest weight voxel is one-hot of b, so that every bone voxel moves rigidly out to its
    faces, as the piecewise-rigid baseline moves it.  Returns (whether one was found, its
    physical point)."""
    y0, y1, y2 = _affine(opm, x, y, z)
    for which in range(2):
        b = bone_a if which == 0 else bone_b
        if b < 0:
            continue
        s0, s1, s2 = _affine(inv[b], y0, y1, y2)
        if _nearest_bone(s0, s1, s2, wpi, wfull, wlay, widx, wval) == b:
            return True, s0, s1, s2
    return False, w0, w1, w2


@njit(fastmath=False, cache=True, inline="always")
def _polish(x, y, z, w0, w1, w2, chord, stop, max_res, tol, iterations, opm, oti, pout, wpi, wfull, wlay, widx, wval,
            fwd, dq, blend, acc, touched, m, xs, xb, wanted, nscratch):
    """The pre-image of output voxel (x, y, z) from its scan-converted (affine) one, physical w:
    the chord iteration ``w <- w + A (y - M(w) w)`` (``chord``: A, the tetrahedron's inverse, row
    by row) until the residual (output voxels) is at most ``stop``; where it ends above
    ``max_res``, damped Newton (:func:`volpipe.preimage._newton`, to ``tol``) from the affine
    pre-image.  Returns (whether the residual is at most ``max_res``, the physical point)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = chord
    s0, s1, s2 = w0, w1, w2
    rn = 0.0
    for it in range(iterations + 1):
        f0, f1, f2 = _forward_point(w0, w1, w2, oti, wpi, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m)
        g0, g1, g2 = x - f0, y - f1, z - f2
        rn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        if rn <= stop or it == iterations:
            break
        w0 += a00 * g0 + a01 * g1 + a02 * g2
        w1 += a10 * g0 + a11 * g1 + a12 * g2
        w2 += a20 * g0 + a21 * g1 + a22 * g2
    if rn <= max_res:
        return True, w0, w1, w2
    # the chord iteration failed (the blend bends too much over the tetrahedron): damped Newton
    # from the affine pre-image
    y0, y1, y2 = _affine(opm, x, y, z)
    xs[0], xs[1], xs[2] = s0, s1, s2
    rn, _ = _newton(y0, y1, y2, xs, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, _EMPTY_U8, wanted,
                    _EMPTY_FIELD, fwd, dq, blend, 0, acc, touched, m, nscratch)
    return rn <= max_res, xb[0], xb[1], xb[2]


@njit(fastmath=False, cache=True, inline="always")
def _section_rows(v, z, lo, hi):
    """The y range (lowest, highest) of the section of the tetrahedron with output-index corners
    ``v`` (4, 3) by the plane at ``z``, moved into the tetrahedron's z range [lo, hi]: the rows of a
    plane that can hold its voxels (the barycentric coordinates decide which do)."""
    zc = min(max(float(z), lo), hi)
    ya = np.inf
    yb = -np.inf
    for i in range(3):
        for j in range(i + 1, 4):
            zi, zj = v[i, 2], v[j, 2]
            if min(zi, zj) <= zc <= max(zi, zj):
                if zi == zj:
                    ya = min(ya, min(v[i, 1], v[j, 1]))
                    yb = max(yb, max(v[i, 1], v[j, 1]))
                else:
                    yy = v[i, 1] + (zc - zi) / (zj - zi) * (v[j, 1] - v[i, 1])
                    ya = min(ya, yy)
                    yb = max(yb, yy)
    return ya, yb


@njit(fastmath=False, cache=True, inline="always")
def _clip_row(lo, hi, slope, offset, inverse, slack):
    """The part of the row's x range [lo, hi] where ``slope * x + offset`` (``inverse`` =
    1 / slope, or anything when the slope is 0) is at least ``-slack``."""
    if slope > 0.0:
        return max(lo, (-slack - offset) * inverse), hi
    if slope < 0.0:
        return lo, min(hi, (-slack - offset) * inverse)
    return (lo, hi) if offset >= -slack else (lo, -1.0)


@njit(fastmath=False, cache=True, inline="always")
def _tet_region(v, u, planes):
    """The region of one tetrahedron (posed output-index corners ``v`` (4, 3) and physical rest
    corners ``u`` (4, 3)) for :func:`_scan_convex`: its 4 half-spaces into ``planes``, and
    (whether it is not flat, its box, the rest point of output index 0, its chord, whether it
    keeps its orientation)."""
    d00, d01, d02 = v[1, 0] - v[0, 0], v[2, 0] - v[0, 0], v[3, 0] - v[0, 0]
    d10, d11, d12 = v[1, 1] - v[0, 1], v[2, 1] - v[0, 1], v[3, 1] - v[0, 1]
    d20, d21, d22 = v[1, 2] - v[0, 2], v[2, 2] - v[0, 2], v[3, 2] - v[0, 2]
    d = (d00, d01, d02, d10, d11, d12, d20, d21, d22)
    det = _det3(d)
    if abs(det) < 1e-12:
        return False, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), d, False
    inverse = _inverse3(d, 1.0 / det)  # D^-1: output index offset -> barycentric coordinates 1..3
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = inverse
    u00, u01, u02 = u[1, 0] - u[0, 0], u[2, 0] - u[0, 0], u[3, 0] - u[0, 0]
    u10, u11, u12 = u[1, 1] - u[0, 1], u[2, 1] - u[0, 1], u[3, 1] - u[0, 1]
    u20, u21, u22 = u[1, 2] - u[0, 2], u[2, 2] - u[0, 2], u[3, 2] - u[0, 2]
    um = (u00, u01, u02, u10, u11, u12, u20, u21, u22)
    keeps = (_det3(um) > 0) == (det > 0)  # the tetrahedron keeps its orientation (not a fold's middle layer)
    chord = _product3(um, inverse)  # A = U D^-1: output index offset -> physical rest offset
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = chord
    # barycentric coordinates 1..3 (rows of D^-1 applied to the offset from corner 0), and the 4th,
    # 1 minus the others: each at least -_EPS
    for q, (g0, g1, g2) in enumerate(((i00, i01, i02), (i10, i11, i12), (i20, i21, i22))):
        _set_plane(planes, q, g0, g1, g2, -(g0 * v[0, 0] + g1 * v[0, 1] + g2 * v[0, 2]), _EPS)
    _set_plane(planes, 3, -(i00 + i10 + i20), -(i01 + i11 + i21), -(i02 + i12 + i22),
               1.0 - planes[0, 3] - planes[1, 3] - planes[2, 3], _EPS)
    lo0 = min(min(v[0, 0], v[1, 0]), min(v[2, 0], v[3, 0]))
    hi0 = max(max(v[0, 0], v[1, 0]), max(v[2, 0], v[3, 0]))
    lo1 = min(min(v[0, 1], v[1, 1]), min(v[2, 1], v[3, 1]))
    hi1 = max(max(v[0, 1], v[1, 1]), max(v[2, 1], v[3, 1]))
    lo2 = min(min(v[0, 2], v[1, 2]), min(v[2, 2], v[3, 2]))
    hi2 = max(max(v[0, 2], v[1, 2]), max(v[2, 2], v[3, 2]))
    origin = (u[0, 0] - (a00 * v[0, 0] + a01 * v[0, 1] + a02 * v[0, 2]),
              u[0, 1] - (a10 * v[0, 0] + a11 * v[0, 1] + a12 * v[0, 2]),
              u[0, 2] - (a20 * v[0, 0] + a21 * v[0, 1] + a22 * v[0, 2]))
    return True, (lo0, hi0, lo1, hi1, lo2, hi2), origin, chord, keeps


@njit(fastmath=False, cache=True, inline="always")
def _cell_region(cv, cu, budget, planes):
    """The region of a whole cell (posed output-index corners ``cv`` (2, 2, 2, 3) and physical rest
    corners ``cu``, both [dz, dy, dx]) for :func:`_scan_convex`, by one affine map, the least-squares one of its corners,
    where that strays at most ``budget`` output voxels from every corner (so from its Kuhn
    tetrahedra's piecewise-affine map: each point of theirs is a convex combination of the
    corners) and every tetrahedron keeps the cell's orientation.  Its posed region is taken as
    much wider as the map strays (each local coordinate in [-s, 1 + s], ``s`` the stray's share
    of it), so that no voxel that a tetrahedron would cover is missed; that margin yields to the
    neighbours' own regions (:func:`_scan_convex`).  One region of a few rows instead of six
    thin ones: the same voxels, at a fraction of the rows.  Its 6 half-spaces go into
    ``planes``; returns (whether the cell is scanned whole, else its tetrahedra are, its box, the
    rest point of output index 0, its chord, whether it keeps its orientation)."""
    # local coordinates s in [0, 1]^3 (x, y, z) -> output index: m + F (s - 1/2), F's columns the
    # mean edges along x, y and z
    f00 = f10 = f20 = f01 = f11 = f21 = f02 = f12 = f22 = 0.0
    m0 = m1 = m2 = 0.0
    for dz in range(2):
        for dy in range(2):
            for dx in range(2):
                sx, sy, sz = 2 * dx - 1, 2 * dy - 1, 2 * dz - 1
                c0, c1, c2 = cv[dz, dy, dx, 0], cv[dz, dy, dx, 1], cv[dz, dy, dx, 2]
                m0 += c0
                m1 += c1
                m2 += c2
                f00 += sx * c0
                f10 += sx * c1
                f20 += sx * c2
                f01 += sy * c0
                f11 += sy * c1
                f21 += sy * c2
                f02 += sz * c0
                f12 += sz * c1
                f22 += sz * c2
    m0, m1, m2 = m0 / 8.0, m1 / 8.0, m2 / 8.0
    f00, f10, f20, f01, f11, f21 = f00 / 4.0, f10 / 4.0, f20 / 4.0, f01 / 4.0, f11 / 4.0, f21 / 4.0
    f02, f12, f22 = f02 / 4.0, f12 / 4.0, f22 / 4.0
    stray = 0.0
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    for dz in range(2):
        for dy in range(2):
            for dx in range(2):
                hx, hy, hz = dx - 0.5, dy - 0.5, dz - 0.5
                g0 = m0 + f00 * hx + f01 * hy + f02 * hz - cv[dz, dy, dx, 0]
                g1 = m1 + f10 * hx + f11 * hy + f12 * hz - cv[dz, dy, dx, 1]
                g2 = m2 + f20 * hx + f21 * hy + f22 * hz - cv[dz, dy, dx, 2]
                stray = max(stray, math.sqrt(g0 * g0 + g1 * g1 + g2 * g2))
                lo0, hi0 = min(lo0, cv[dz, dy, dx, 0]), max(hi0, cv[dz, dy, dx, 0])
                lo1, hi1 = min(lo1, cv[dz, dy, dx, 1]), max(hi1, cv[dz, dy, dx, 1])
                lo2, hi2 = min(lo2, cv[dz, dy, dx, 2]), max(hi2, cv[dz, dy, dx, 2])
    f = (f00, f01, f02, f10, f11, f12, f20, f21, f22)
    box = (lo0 - stray, hi0 + stray, lo1 - stray, hi1 + stray, lo2 - stray, hi2 + stray)
    if not stray <= budget:
        return False, box, (0.0, 0.0, 0.0), f, False
    det = _det3(f)
    if abs(det) < 1e-12:
        return False, box, (0.0, 0.0, 0.0), f, False
    # the rest corners: an exact parallelepiped, x = cu[0, 0, 0] + U s
    u00, u10, u20 = cu[0, 0, 1, 0] - cu[0, 0, 0, 0], cu[0, 0, 1, 1] - cu[0, 0, 0, 1], cu[0, 0, 1, 2] - cu[0, 0, 0, 2]
    u01, u11, u21 = cu[0, 1, 0, 0] - cu[0, 0, 0, 0], cu[0, 1, 0, 1] - cu[0, 0, 0, 1], cu[0, 1, 0, 2] - cu[0, 0, 0, 2]
    u02, u12, u22 = cu[1, 0, 0, 0] - cu[0, 0, 0, 0], cu[1, 0, 0, 1] - cu[0, 0, 0, 1], cu[1, 0, 0, 2] - cu[0, 0, 0, 2]
    um = (u00, u01, u02, u10, u11, u12, u20, u21, u22)
    keeps = (_det3(um) > 0) == (det > 0)
    # every tetrahedron must keep the cell's orientation (else the fold's layers are the
    # tetrahedra's to sort out)
    for t in range(6):
        k = _tet_corners(t)
        d = _corner_det(cv, k)
        du = _corner_det(cu, k)
        if d == 0.0 or du == 0.0 or ((du > 0) == (d > 0)) != keeps:
            return False, box, (0.0, 0.0, 0.0), f, False
    inverse = _inverse3(f, 1.0 / det)  # F^-1: output index offset -> local offset
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = inverse
    q = 0
    for g0, g1, g2 in ((i00, i01, i02), (i10, i11, i12), (i20, i21, i22)):
        s0 = 0.5 - (g0 * m0 + g1 * m1 + g2 * m2)  # local coordinate at output index 0
        slack = stray * math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) + _EPS
        _set_plane(planes, q, g0, g1, g2, s0, slack)  # s >= -slack
        _set_plane(planes, q + 1, -g0, -g1, -g2, 1.0 - s0, slack)  # s <= 1 + slack
        q += 2
    chord = _product3(um, inverse)  # A = U F^-1: output index offset -> physical rest offset
    # the rest point of output index 0: cu[0, 0, 0] + U (s0 of each axis)
    s0x, s0y, s0z = planes[0, 3], planes[2, 3], planes[4, 3]
    origin = (cu[0, 0, 0, 0] + u00 * s0x + u01 * s0y + u02 * s0z, cu[0, 0, 0, 1] + u10 * s0x + u11 * s0y + u12 * s0z,
              cu[0, 0, 0, 2] + u20 * s0x + u21 * s0y + u22 * s0z)
    return True, box, origin, chord, keeps


@njit(fastmath=False, cache=True, inline="always")
def _corner_det(c, k):
    """The determinant of the edges from the first corner of ``k`` (:func:`_tet_corners`) to the
    others, of corner array ``c`` [dz, dy, dx, 3]."""
    x0, y0, z0 = c[k[2], k[1], k[0], 0], c[k[2], k[1], k[0], 1], c[k[2], k[1], k[0], 2]
    e00, e10, e20 = c[k[5], k[4], k[3], 0] - x0, c[k[5], k[4], k[3], 1] - y0, c[k[5], k[4], k[3], 2] - z0
    e01, e11, e21 = c[k[8], k[7], k[6], 0] - x0, c[k[8], k[7], k[6], 1] - y0, c[k[8], k[7], k[6], 2] - z0
    e02, e12, e22 = c[k[11], k[10], k[9], 0] - x0, c[k[11], k[10], k[9], 1] - y0, c[k[11], k[10], k[9], 2] - z0
    return _det3((e00, e01, e02, e10, e11, e12, e20, e21, e22))


@njit(fastmath=False, cache=True, inline="always")
def _det3(a):
    """The determinant of 3 x 3 matrix ``a`` (9 floats, row by row)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    return a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)


@njit(fastmath=False, cache=True, inline="always")
def _inverse3(a, r):
    """The inverse of 3 x 3 matrix ``a`` (9 floats, row by row) whose determinant is ``1 / r``."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    return ((a11 * a22 - a12 * a21) * r, (a02 * a21 - a01 * a22) * r, (a01 * a12 - a02 * a11) * r,
            (a12 * a20 - a10 * a22) * r, (a00 * a22 - a02 * a20) * r, (a02 * a10 - a00 * a12) * r,
            (a10 * a21 - a11 * a20) * r, (a01 * a20 - a00 * a21) * r, (a00 * a11 - a01 * a10) * r)


@njit(fastmath=False, cache=True, inline="always")
def _product3(a, b):
    """The product ``a b`` of two 3 x 3 matrices (9 floats each, row by row)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = b
    return (a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21, a00 * b02 + a01 * b12 + a02 * b22,
            a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21, a10 * b02 + a11 * b12 + a12 * b22,
            a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21, a20 * b02 + a21 * b12 + a22 * b22)


@njit(fastmath=False, cache=True, inline="always")
def _set_plane(planes, q, g0, g1, g2, offset, slack):
    """Row q of ``planes``: the half-space ``g . (x, y, z) + offset >= -slack`` of output indices
    (with 1 / g0, for the rows' clipping)."""
    planes[q, 0] = g0
    planes[q, 1] = g1
    planes[q, 2] = g2
    planes[q, 3] = offset
    planes[q, 4] = slack
    planes[q, 5] = 1.0 / g0 if g0 != 0.0 else 0.0


@njit(fastmath=False, cache=True, inline="always")
def _scan_convex(v, sections, box, origin, chord, keeps, z_lo, z_hi, arrays, grids, bones, cell, options, scratch):
    """Scan-convert the convex region of the first half-spaces of ``scratch``'s planes
    (:func:`_set_plane`: a tetrahedron's 4 with ``sections``, else a whole cell's 6) within
    ``box`` (lo, hi of output index x, y, z, widened by ``_EPS``) into the output planes [z_lo, z_hi), row by row; its pre-images are affine: physical rest
    point ``origin + chord . (x, y, z)`` (``chord``: 9 floats, row by row).  With ``sections``
    the region is the tetrahedron of corners ``v`` (4, 3), whose sections by each plane bound its
    rows; without, it is a whole cell taken wider than its own (:func:`_cell_region`): a voxel in
    that margin has a lower priority than one in a region's own (a tetrahedron's, or the cell's)
    and takes its pre-image only within ``max_res`` of it (measured); a pre-image of the cell that
    strays off the rest grid's faces (by the margin at most) is sampled on them.

    The arguments come in tuples (numba inlines no function of more than some 30 arguments):
    ``arrays`` (out, status, prio, pre, rest, body, widx, wval: the output arrays hold the box of
    the output grid from voxel ``ooff``, the rest and body arrays the region of ``rlay``),
    ``grids`` (rlay, rfull, rpi, opm, oti, pout, wpi, wfull, wlay, ooff, held: the box of
    ``rlay``, :func:`volpipe.preimage._dense_box`, when it is dense; output indices are the
    whole output grid's, z_lo and z_hi too), ``bones`` (fwd, inv, dq), ``cell`` (its rigid bone,
    two bones met, body class, whether to polish), ``options`` (keep_pre, nearest, default,
    bone_priority, blend, tol, air_tol (the polish's target in the air), max_res, iterations,
    dense: whether ``rlay`` is a box in C order) and ``scratch`` (the
    blend's, then Newton's start, best point, 15 floats, an empty, writable flag array (no tile
    is ever missing in memory) and the (6, 6) planes)."""
    out, status, prio, pre, rest, body, widx, wval = arrays
    rlay, rfull, rpi, opm, oti, pout, wpi, wfull, wlay, ooff, held = grids
    fwd, inv, dq = bones
    rigid, bone_a, bone_b, klass, polish = cell
    keep_pre, nearest, default, bone_priority, blend, tol, air_tol, max_res, iterations, dense = options
    acc, touched, m, xs, xb, nscratch, wanted, planes = scratch
    lo0, hi0, lo1, hi1, lo2, hi2 = box
    n = 4 if sections else 6  # the region's half-spaces
    oz, oy, ox = ooff[0], ooff[1], ooff[2]
    ez_, ey_, ex_ = oz + out.shape[0], oy + out.shape[1], ox + out.shape[2]  # the box's ends
    zlo = max(int(math.ceil(lo2 - _EPS)), z_lo, oz)
    zhi = min(int(math.floor(hi2 + _EPS)), z_hi - 1, ez_ - 1)
    ylo = max(int(math.ceil(lo1 - _EPS)), oy)
    yhi = min(int(math.floor(hi1 + _EPS)), ey_ - 1)
    xlo = max(int(math.ceil(lo0 - _EPS)), ox)
    xhi = min(int(math.floor(hi0 + _EPS)), ex_ - 1)
    if zlo > zhi or ylo > yhi or xlo > xhi:
        return
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = chord
    snap = bone_priority and rigid < 0 and bone_a >= 0
    if rigid >= 0:
        level = _LEVEL_BONE
    elif klass == _AIR:
        level = _LEVEL_AIR
    else:
        level = _LEVEL_BODY  # a mixed cell looks the body mask up per voxel
    top = 4 * (_LEVEL_BONE if snap else level) + 3
    stop = air_tol if klass == _AIR else tol  # the polish's target: air holds no anatomy
    # the rest grid's continuous index along a row: its value at x = 0, plus (q0, q1, q2) per voxel
    q0 = rpi[0, 0] * a00 + rpi[0, 1] * a10 + rpi[0, 2] * a20
    q1 = rpi[1, 0] * a00 + rpi[1, 1] * a10 + rpi[1, 2] * a20
    q2 = rpi[2, 0] * a00 + rpi[2, 1] * a10 + rpi[2, 2] * a20
    for z in range(zlo, zhi + 1):
        zylo, zyhi = ylo, yhi
        if sections:
            ya, yb = _section_rows(v, z, lo2, hi2)
            zylo = max(int(math.ceil(ya - _ROW_SLACK)), ylo)
            zyhi = min(int(math.floor(yb + _ROW_SLACK)), yhi)
        for y in range(zylo, zyhi + 1):
            lo = float(xlo)
            hi = float(xhi)
            clo = lo
            chi = hi
            for q in range(n):
                at = planes[q, 1] * y + planes[q, 2] * z + planes[q, 3]
                lo, hi = _clip_row(lo, hi, planes[q, 0], at, planes[q, 5], planes[q, 4])
                if not sections:  # the cell's own region, without the margin
                    clo, chi = _clip_row(clo, chi, planes[q, 0], at, planes[q, 5], _EPS)
            if lo <= hi:
                c0 = origin[0] + a01 * y + a02 * z
                c1 = origin[1] + a11 * y + a12 * z
                c2 = origin[2] + a21 * y + a22 * z
                e0, e1, e2 = _affine(rpi, c0, c1, c2)
                for x in range(int(math.ceil(lo)), int(math.floor(hi)) + 1):
                    if top <= prio[z - oz, y - oy, x - ox]:
                        continue
                    w0 = c0 + a00 * x
                    w1 = c1 + a10 * x
                    w2 = c2 + a20 * x
                    lev = level
                    snapped = False
                    if snap:  # the bone's rigid pre-image, or w unchanged
                        snapped, w0, w1, w2 = _snap_to_bone(x, y, z, w0, w1, w2, bone_a, bone_b, opm, inv, wpi, wfull,
                                                            wlay, widx, wval)
                        if snapped:
                            lev = _LEVEL_BONE
                    if polish and not snapped:
                        found, w0, w1, w2 = _polish(x, y, z, w0, w1, w2, chord, stop, max_res, tol, iterations, opm, oti,
                                                    pout, wpi, wfull, wlay, widx, wval, fwd, dq, blend, acc, touched, m,
                                                    xs, xb, wanted, nscratch)
                        if not found:
                            continue
                    if klass == _MIXED and not snapped and rigid < 0:
                        lev = _LEVEL_BODY if _in_body(body, rlay, rfull, rpi, w0, w1, w2) == 1 else _LEVEL_AIR
                    core = clo <= x <= chi
                    p = 4 * lev + (2 if keeps else 0) + (1 if core else 0)
                    if p <= prio[z - oz, y - oy, x - ox]:
                        continue
                    if not core and not snapped:  # the margin of a whole cell: the blend's own word
                        f0, f1, f2 = _forward_point(w0, w1, w2, oti, wpi, wfull, wlay, widx, wval, fwd, dq, blend, acc,
                                                    touched, m)
                        if (x - f0) ** 2 + (y - f1) ** 2 + (z - f2) ** 2 > max_res * max_res:
                            continue
                    if polish or snapped:
                        ux, uy, uz = _affine(rpi, w0, w1, w2)
                    else:
                        ux, uy, uz = e0 + q0 * x, e1 + q1 * x, e2 + q2 * x
                    if not sections:  # a whole cell's map may stray off the grid's faces by its margin
                        ux = min(max(ux, -0.5), rfull[2] - 0.5)
                        uy = min(max(uy, -0.5), rfull[1] - 0.5)
                        uz = min(max(uz, -0.5), rfull[0] - 0.5)
                    if dense:  # a box in C order: products for the element offsets
                        val, inside = _sample_dense(rest, rfull, held, ux, uy, uz, nearest, default)
                    else:  # through the tables of a tiled layout
                        val, inside, miss = _sample_index(rest, rlay, rfull, ux, uy, uz, nearest, default)
                        inside = inside and not miss
                    if not inside:
                        continue
                    prio[z - oz, y - oy, x - ox] = p
                    out[z - oz, y - oy, x - ox] = val
                    status[z - oz, y - oy, x - ox] = 1
                    if keep_pre:
                        pre[z - oz, y - oy, x - ox, 0] = w0
                        pre[z - oz, y - oy, x - ox, 1] = w1
                        pre[z - oz, y - oy, x - ox, 2] = w2


def _scan_slabs(out, status, pre, keep_pre, step, fine_step, images, fine, fine_polish, fine_slot, plan, affine, rigid, bone_a,
                bone_b, klass, rest, body, rlay, rfull, rpi, nearest, default, bone_priority, opm, oti, pout, wtp, wpi,
                wfull, wlay, widx, wval, fwd, inv, dq, blend, tol, air_tol, max_res, iterations, c0, ooff, dense):
    """Scan-convert every cell that is not skipped into ``out``/``status`` (and ``pre``, the
    physical pre-images, when ``keep_pre``), slab by slab of output planes (in parallel, in
    :data:`_scan`); ``affine``: per cell, how far (output voxels) one affine map of the whole
    cell may stray from its corners (:func:`_cell_region`; negative: scan its tetrahedra); the
    cells (``plan``, ``affine`` and the arrays of :func:`_cell_planes`) are those of the
    box from cell ``c0`` (zyx), the output arrays the box of the output grid from voxel ``ooff``
    (zyx), the rest and body arrays the region of ``rlay`` (a box in C order when ``dense``, else
    any layout, e.g. the tile pool's), so that a chunked block computes exactly what the whole
    grid's scan computes there."""
    nz = out.shape[0]
    cz, cy, cx = plan.shape
    zmin = np.empty((cz, cy, cx), np.int64)
    zmax = np.empty((cz, cy, cx), np.int64)
    for kz in prange(cz):
        for ky in range(cy):
            for kx in range(cx):
                lo = np.inf
                hi = -np.inf
                if plan[kz, ky, kx] == _FINE:
                    q = fine_slot[kz, ky, kx]
                    z0, y0, x0 = (c0[0] + kz) * step, (c0[1] + ky) * step, (c0[2] + kx) * step
                    ez = min(z0 + step, wfull[0] - 1) - z0
                    ey = min(y0 + step, wfull[1] - 1) - y0
                    ex = min(x0 + step, wfull[2] - 1) - x0
                    for a in range(-(-ez // fine_step) + 1):
                        for b in range(-(-ey // fine_step) + 1):
                            for c in range(-(-ex // fine_step) + 1):
                                lo = min(lo, fine[q, a, b, c, 2])
                                hi = max(hi, fine[q, a, b, c, 2])
                else:
                    for dz in range(2):
                        for dy in range(2):
                            for dx in range(2):
                                lo = min(lo, images[kz + dz, ky + dy, kx + dx, 2])
                                hi = max(hi, images[kz + dz, ky + dy, kx + dx, 2])
                    slack = max(affine[kz, ky, kx], 0.0)  # a whole cell's region is that much wider
                    lo -= slack
                    hi += slack
                zmin[kz, ky, kx] = int(math.floor(lo)) if np.isfinite(lo) else 1 << 40
                zmax[kz, ky, kx] = int(math.ceil(hi)) if np.isfinite(hi) else -(1 << 40)
    prio = np.full(out.shape, -1, np.int8)
    nslab = (nz + _SLAB - 1) // _SLAB
    for sl in prange(nslab):
        # the slab's scratch, allocated here: _scan_slab runs without reference counting
        acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
        scratch = (acc, touched, m, np.empty(3), np.empty(3), np.empty(15), np.zeros(0, np.uint8), np.empty((6, 6)))
        corners = (np.empty((4, 3)), np.empty((4, 3)), np.empty((2, 2, 2, 3)), np.empty((2, 2, 2, 3)))
        _scan_slab(np.int64(sl), out, status, pre, keep_pre, step, fine_step, images, fine, fine_polish, fine_slot, plan, affine,
                   rigid, bone_a, bone_b,
                   klass, rest, body, rlay, rfull, rpi, nearest, default, bone_priority, opm, oti, pout, wtp, wpi,
                   wfull, wlay, widx, wval, fwd, inv, dq, blend, tol, air_tol, max_res, iterations, prio, zmin, zmax,
                   c0, ooff, dense, scratch, corners)


@njit(fastmath=False, cache=True, _nrt=False)
def _scan_slab(sl, out, status, pre, keep_pre, step, fine_step, images, fine, fine_polish, fine_slot, plan, affine, rigid,
               bone_a, bone_b, klass,
               rest, body, rlay, rfull, rpi, nearest, default, bone_priority, opm, oti, pout, wtp, wpi, wfull,
               wlay, widx, wval, fwd, inv, dq, blend, tol, air_tol, max_res, iterations, prio, zmin, zmax, c0, ooff,
               dense, scratch, corners):
    """Scan-convert the cells that reach output slab ``sl`` (planes [sl * _SLAB, sl * _SLAB + _SLAB)
    of the output box from voxel ``ooff``), in the cells' order; ``scratch`` (:func:`_scan_convex`'s)
    and ``corners`` (a tetrahedron's posed and rest corners (4, 3), a cell's (2, 2, 2, 3)) are the
    caller's.  Compiled without reference counting: numba's would count every array that the
    voxel loop takes out of a tuple (the layouts' tables, the arrays passed down in tuples), an
    atomic operation per voxel that made the sampling several times slower."""
    nz = out.shape[0]
    cz, cy, cx = plan.shape
    z_lo = ooff[0] + sl * _SLAB
    z_hi = min(z_lo + _SLAB, ooff[0] + nz)
    arrays = (out, status, prio, pre, rest, body, widx, wval)
    grids = (rlay, rfull, rpi, opm, oti, pout, wpi, wfull, wlay, ooff, _dense_box(rlay, rfull))  # read once
    bones = (fwd, inv, dq)
    options = (keep_pre, nearest, default, bone_priority, blend, tol, air_tol, max_res, iterations, dense)
    v, u, cv, cu = corners
    planes = scratch[7]
    for kz in range(cz):
        for ky in range(cy):
            for kx in range(cx):
                pl = plan[kz, ky, kx]
                if pl == _SKIP or zmax[kz, ky, kx] < z_lo or zmin[kz, ky, kx] >= z_hi:
                    continue
                z0, y0, x0 = (c0[0] + kz) * step, (c0[1] + ky) * step, (c0[2] + kx) * step
                ez = min(z0 + step, wfull[0] - 1) - z0
                ey = min(y0 + step, wfull[1] - 1) - y0
                ex = min(x0 + step, wfull[2] - 1) - x0
                polish = pl != _LINEAR
                budget = -1.0
                if pl == _FINE:
                    q = fine_slot[kz, ky, kx]
                    nk, nj, ni = -(-ez // fine_step), -(-ey // fine_step), -(-ex // fine_step)
                else:
                    q = -1
                    nk = nj = ni = 1
                    budget = affine[kz, ky, kx]
                slack = max(budget, 0.0)
                cell = (rigid[kz, ky, kx], bone_a[kz, ky, kx], bone_b[kz, ky, kx], klass[kz, ky, kx], polish)
                for k in range(nk):
                    for j in range(nj):
                        for i in range(ni):
                            lo = np.inf
                            hi = -np.inf
                            for dz in range(2):
                                for dy in range(2):
                                    for dx in range(2):
                                        if q >= 0:
                                            gz = z0 + min((k + dz) * fine_step, ez)
                                            gy = y0 + min((j + dy) * fine_step, ey)
                                            gx = x0 + min((i + dx) * fine_step, ex)
                                            for c in range(3):
                                                cv[dz, dy, dx, c] = fine[q, k + dz, j + dy, i + dx, c]
                                        else:
                                            gz, gy, gx = z0 + dz * ez, y0 + dy * ey, x0 + dx * ex
                                            for c in range(3):
                                                cv[dz, dy, dx, c] = images[kz + dz, ky + dy, kx + dx, c]
                                        lo = min(lo, cv[dz, dy, dx, 2])
                                        hi = max(hi, cv[dz, dy, dx, 2])
                                        p0, p1, p2 = _affine(wtp, _outer(gx, wfull[2]), _outer(gy, wfull[1]),
                                                             _outer(gz, wfull[0]))
                                        cu[dz, dy, dx, 0] = p0
                                        cu[dz, dy, dx, 1] = p1
                                        cu[dz, dy, dx, 2] = p2
                            if not (hi + slack >= z_lo - _EPS and lo - slack <= z_hi - 1 + _EPS):
                                continue
                            whole = False
                            box = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                            origin = (0.0, 0.0, 0.0)
                            chord = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                            keeps = False
                            if q >= 0:
                                polish = fine_polish[q, k, j, i]
                                cell = (rigid[kz, ky, kx], bone_a[kz, ky, kx], bone_b[kz, ky, kx], klass[kz, ky, kx],
                                        polish)
                            elif budget >= 0.0:
                                whole, box, origin, chord, keeps = _cell_region(cv, cu, budget, planes)
                            # the whole cell, or its 6 tetrahedra: one call of _scan_convex, whose
                            # voxel loop numba then compiles once, not twice
                            for t in range(1 if whole else 6):
                                if not whole:
                                    corners = _tet_corners(t)
                                    for n in range(4):
                                        dx, dy, dz = corners[3 * n], corners[3 * n + 1], corners[3 * n + 2]
                                        for c in range(3):
                                            v[n, c] = cv[dz, dy, dx, c]
                                            u[n, c] = cu[dz, dy, dx, c]
                                    solid, box, origin, chord, keeps = _tet_region(v, u, planes)
                                    if not solid:
                                        continue
                                _scan_convex(v, not whole, box, origin, chord, keeps, z_lo, z_hi, arrays, grids, bones,
                                             cell, options, scratch)


# in memory: planes, cells or slabs in parallel threads; in a chunked block (a dask task): one
# thread, without the GIL (dask's threads run the blocks in parallel)
_lattice, _lattice_serial = _parallel_and_serial(_lattice_planes)
_cells, _cells_serial = _parallel_and_serial(_cell_planes)
_fine_nodes, _fine_nodes_serial = _parallel_and_serial(_fine_corners)
_scan, _scan_serial = _parallel_and_serial(_scan_slabs)


@njit(parallel=True, fastmath=False, cache=True)
def _residuals(status, pre, opm, pout, wpi, wfull, wlay, widx, wval, fwd, dq, blend):
    """|M(x) x - y| in output voxels of every output voxel with a pre-image (NaN elsewhere); for a
    pre-image nearest a bone voxel (one-hot weights of bone b), which bone priority moves rigidly
    out to its faces, the smaller of that and |T_b x - y| (0 where the bone took the voxel)."""
    nz, ny, nx = status.shape
    res = np.full((nz, ny, nx), np.nan, np.float32)
    for z in prange(nz):
        acc, touched, m = _blend_scratch(fwd.shape[0], widx.shape[1])
        for y in range(ny):
            for x in range(nx):
                if status[z, y, x]:
                    y0, y1, y2 = _affine(opm, x, y, z)
                    p0, p1, p2 = pre[z, y, x, 0], pre[z, y, x, 1], pre[z, y, x, 2]
                    r = _residual_at(p0, p1, p2, y0, y1, y2, pout, wpi, wfull, wlay, widx, wval, _EMPTY_U8,
                                     _EMPTY_FIELD, fwd, dq, blend, 0, acc, touched, m)
                    b = _nearest_bone(p0, p1, p2, wpi, wfull, wlay, widx, wval)
                    if b >= 0:
                        t0, t1, t2 = _affine(fwd[b], p0, p1, p2)
                        r = min(r, _output_norm(pout, t0 - y0, t1 - y1, t2 - y2))
                    res[z, y, x] = r
    return res
