"""Per-voxel skinning weights of the base pose, and their ``weights.zarr`` store.

Every voxel of the base volume gets up to ``K`` (bone, weight) pairs; the deform stage blends the
bones' rigid transforms with them (volume skeletal-subspace deformation, Rhee et al. 2007, §5).

Features (the constraints every method honours):

* every voxel of a bone's label carries exactly one-hot weights of its own bone (so the bone's
  iso-surface carries weight 1 for that bone and the bone moves rigidly);
* the vertices of the aligned generic model, when given, carry their surface weights.

Two methods fill in the soft tissue between the features:

``harmonic``
    Laplace's equation on the voxel grid inside the body (Neumann at the skin, anisotropic
    spacing in the 7-point stencil), bones as Dirichlet constraints, surface features as soft
    (penalty) constraints at their nearest grid cells.  All bones share one algebraic-multigrid
    hierarchy (pyamg smoothed aggregation as a CG preconditioner).  Large volumes are solved on a
    grid coarsened by an integer factor, interpolated trilinearly to the full grid and relaxed
    there by a few weighted-Jacobi sweeps (which remove most of the coarse error at the joints).
    By the discrete maximum principle the weights lie in [0, 1] and sum to 1.
``rbf``
    The paper's radial-basis-function interpolation of the features (scipy
    ``RBFInterpolator``, thin-plate spline with a linear polynomial by default) on a subsample of
    the feature points, evaluated on the (coarse) grid inside the body, then clipped to [0, 1]
    and renormalised, which fixes the overshoot of the plain RBF.

Contacts (``contacts="separate"``, the default): every soft-tissue cell lies in the region of a
bone (its nearest bone cell, grown through the body so that each region is connected to its
bone). Two bones that share no joint are in *contact* where their regions meet only in a layer
of tissue that reaches no deeper from the skin than about its distance to the bones: two
adducted fingers pressed together in the scan. Their tissue is not attached there: ``harmonic``
drops the stencil's links across the contact (Neumann there, as at the skin) and a surface
feature's weights of the bones not linked to its cell's region (in contact with it, or apart
from it: regions that do not meet); ``rbf`` drops a cell's weights of those bones (both
renormalise what is left). Without it, a finger's flesh at the contact carried up to half the
weight of the finger beside it and was dragged along when only that one moved. Regions that meet
deep in the body (the tissue between a radius and an ulna, or between metacarpals) stay
attached. ``contacts="attached"`` diffuses across every contact (the body as one block).

Outside the body (and in body parts that hold no bone) the weights are those of the nearest
domain cell, blended into a Gaussian-smoothed copy held on a coarser grid as the distance from
the skin grows; then the field is interpolated trilinearly to the full grid, bone voxels are set
one-hot, the ``K`` largest weights are kept and renormalised (one numba pass).

One-hot means bone: the deform stage gives a voxel whose weights are one-hot the bone's priority
where the blend folds (bone over soft tissue).  So a voxel that is not bone never has one-hot
weights (with ``K >= 2``): where its weights came out as one bone's alone (far from every other
bone, or after sharpening) its second slot keeps ``_SOFT_FLOOR`` (4e-6), on the same bone when
it has no other, so that it still moves exactly as that bone does.

Sharpness: :func:`sharpen_weights` raises the soft-tissue weights to a power and renormalises
them (bone voxels stay one-hot and no other voxel becomes one-hot; sums, bounds and the top-``K``
bones are kept), which narrows the blend zones around the joints; :func:`calibrate_sharpness`
picks that power from the subject's own scanned poses: the one whose reposed base scan agrees
best (smoothed NCC, as ``reposed/<pose>.json`` reports it) with the scans of the other poses,
through their registered bone transforms.

Memory: the solve grid holds one (bones) row per domain cell plus one int32 and two float32
values per cell; no (voxels x bones) array is ever built.  On 255 x 255 x 100 grids the peak
is about 0.45 GB (phantom, 10 bones, factor 1) to 0.55 GB (16-bone hand, factor 2 + full-grid
refinement) above the 124 MB of the result.
The solver avoids multi-threaded BLAS/LAPACK calls, whose threads stall on shared cores.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numba
import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import SimpleITK as sitk
from skimage.segmentation import watershed

from volpipe.io import SPACE, InputError, atomic_path, image_geometry, same_geometry
from volpipe.preimage import _ONE_HOT_EPS
from volpipe.skeleton import Skeleton
from volpipe.spatial import apply_matrix, index_to_physical_matrix, physical_to_index_matrix

__all__ = [
    "METHODS",
    "CONTACTS",
    "VoxelWeights",
    "compute_weights",
    "sharpen_weights",
    "calibrate_sharpness",
    "SHARPNESS_CANDIDATES",
    "SHARPNESS_LIMIT",
    "write_weights",
    "read_weights",
    "dense_weights",
]

METHODS = ("harmonic", "rbf")
CONTACTS = ("separate", "attached")
_SEED = 0
_AUTO_UNKNOWNS = {"harmonic": 250_000, "rbf": 40_000}
_CUTOFF = 1e-6  # weights below this are dropped before renormalising
_SOFT_FLOOR = 4 * _ONE_HOT_EPS
"""Least second weight of a voxel that is not bone: the deform stage reads one-hot weights (the
largest within ``_ONE_HOT_EPS`` of 1) as bone, which wins over soft tissue where the blend folds."""
_CONTACT_DEPTH = 1.5  # (depth of a contact) / (its distance to the bones) below which it is one
SHARPNESS_CANDIDATES = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
"""Powers :func:`calibrate_sharpness` tries first (1: the weights as computed)."""
SHARPNESS_LIMIT = 32.0
"""Largest power :func:`calibrate_sharpness` goes on to while the largest power it tried scores
best (by 12, 16, 24 and 32: near it, soft tissue follows its nearest bone almost alone)."""


@dataclass(frozen=True)
class VoxelWeights:
    """Sparse per-voxel skinning weights.

    Attributes
    ----------
    indices : ndarray of shape (Z, Y, X, K), uint8
        Bone indices into ``bones``, by decreasing weight; unused slots hold the best bone with
        weight 0.
    weights : ndarray of shape (Z, Y, X, K), float32
        Weights in [0, 1] summing to 1 per voxel.
    bones : list of str
        Bone names; the skinning joints are the bones' transforms.
    geometry : dict
        ``volpipe.io.image_geometry`` of the base image (size, spacing, origin, direction).
    method : str
        How the weights were computed.
    sharpness : float
        The power the computed weights were raised to (:func:`sharpen_weights`; 1: none).
    """

    indices: np.ndarray
    weights: np.ndarray
    bones: list[str]
    geometry: dict
    method: str = "harmonic"
    sharpness: float = 1.0

    @property
    def max_influences(self) -> int:
        """Number of (bone, weight) slots per voxel, ``K``."""
        return int(self.indices.shape[-1])

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape ``(Z, Y, X)``."""
        return tuple(int(n) for n in self.indices.shape[:3])  # type: ignore[return-value]


# ============================================================================ computing
def compute_weights(
    labels: sitk.Image,
    body: sitk.Image,
    skeleton: Skeleton,
    *,
    method: str = "harmonic",
    surface_points: np.ndarray | None = None,
    surface_weights: np.ndarray | None = None,
    max_influences: int = 4,
    factor: int | None = None,
    max_unknowns: int | None = None,
    tolerance: float = 1e-6,
    refine: int = 16,
    surface_stiffness: float = 1.0,
    outside_sigma_mm: float | None = None,
    rbf_centers: int = 2000,
    rbf_neighbors: int | None = None,
    rbf_kernel: str = "thin_plate_spline",
    rbf_smoothing: float = 0.0,
    contacts: str = "separate",
) -> VoxelWeights:
    """Skinning weights for every voxel of the base-pose grid.

    Parameters
    ----------
    labels : SimpleITK.Image
        Base-pose bone label map (values are ``skeleton.labels``, 0 elsewhere), shape (Z, Y, X)
        as an array.
    body : SimpleITK.Image
        Base-pose body mask on the same grid (non-zero inside).  Bone voxels count as body.
    skeleton : Skeleton
        The bones; the output's ``bones`` (and the columns of ``surface_weights``) follow
        ``skeleton.names``.
    method : {"harmonic", "rbf"}
        How the soft tissue between the features is filled (see the module docstring).
    surface_points : ndarray of shape (V, 3), optional
        LPS mm points (the aligned generic model's vertices) carrying ``surface_weights``.
    surface_weights : ndarray of shape (V, J), optional
        Their weights, columns in ``skeleton.names`` order; rows are renormalised to sum 1.
    max_influences : int
        ``K``, the number of bones kept per voxel (1..255).
    factor : int, optional
        Coarsening factor of the solve grid (cells of factor**3 voxels, weights interpolated
        trilinearly); by default the smallest that leaves at most ``max_unknowns`` body cells.
    max_unknowns : int, optional
        Budget of body cells for the automatic ``factor``: 250 000 for ``harmonic`` (AMG
        unknowns), 40 000 for ``rbf`` (RBF evaluations).
    tolerance : float
        Relative residual of the CG solves (``harmonic``).
    refine : int
        ``harmonic`` with ``factor`` > 1: weighted-Jacobi sweeps of the full-resolution
        system started from the interpolated coarse solution (removes most of the coarse grid's
        error next to the bones and joints); 0 keeps the interpolated coarse solution.
    surface_stiffness : float
        Weight of a surface feature's penalty relative to the stencil's diagonal (``harmonic``).
    outside_sigma_mm : float, optional
        Gaussian width of the smoothing of the weights outside the body, reached over
        ``2 * sigma`` from the skin; default twice the spacing of the smoothing grid (the solve
        grid coarsened to at most 400 000 cells); 0 keeps plain nearest-body-cell values.
    rbf_centers : int
        Largest number of RBF centres (feature points are subsampled, every bone keeps some).
    rbf_neighbors : int, optional
        Passed to ``scipy.interpolate.RBFInterpolator`` (local RBF); None: global.
    rbf_kernel, rbf_smoothing
        Passed to ``RBFInterpolator``.
    contacts : {"separate", "attached"}
        ``"separate"``: the tissue of two bones that share no joint is not attached where their
        regions touch (see the module docstring); ``"attached"``: weights diffuse across
        every contact.

    Returns
    -------
    VoxelWeights
        Indices and weights of shape (Z, Y, X, K) on the grid of ``labels``.

    Raises
    ------
    InputError
        If the grids differ, a label is not a bone of the skeleton, no bone has voxels, an option
        is invalid, or the surface features are malformed.
    """
    if method not in METHODS:
        raise InputError(f"weights option 'method' must be one of {METHODS}, got {method!r}")
    if contacts not in CONTACTS:
        raise InputError(f"weights option 'contacts' must be one of {CONTACTS}, got {contacts!r}")
    if isinstance(max_influences, bool) or not isinstance(max_influences, int) or not 1 <= max_influences <= 255:
        raise InputError(f"weights option 'max_influences' must be an integer in 1..255, got {max_influences!r}")
    if factor is not None and (isinstance(factor, bool) or not isinstance(factor, int) or factor < 1):
        raise InputError(f"weights option 'factor' must be a positive integer, got {factor!r}")
    for key, value in (("tolerance", tolerance), ("surface_stiffness", surface_stiffness),
                       ("max_unknowns", 1 if max_unknowns is None else max_unknowns),
                       ("rbf_centers", rbf_centers)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise InputError(f"weights option {key!r} must be a positive number, got {value!r}")
    if not same_geometry(labels, body):
        raise InputError(
            "weights: the bone label map and the body mask are on different grids "
            f"(labels {image_geometry(labels)}, body {image_geometry(body)})"
        )
    names = skeleton.names
    n_bones = len(names)
    if n_bones > 256:
        raise InputError(f"{skeleton.source}: {n_bones} bones; weights.zarr stores at most 256")

    bone_index = _bone_index_map(sitk.GetArrayViewFromImage(labels), skeleton)
    body_mask = (sitk.GetArrayViewFromImage(body) != 0) | (bone_index >= 0)
    features = _surface_features(surface_points, surface_weights, n_bones)

    spacing_zyx = np.array(labels.GetSpacing(), dtype=float)[::-1]
    if factor is None:
        budget = max_unknowns if max_unknowns is not None else _AUTO_UNKNOWNS[method]
        factor = _auto_factor(int(np.count_nonzero(body_mask)), int(budget))
    grid = _coarse_grid(bone_index, body_mask, n_bones, factor, spacing_zyx)
    attached = _attachment(skeleton) if contacts == "separate" else None
    if method == "harmonic":
        values = _harmonic(grid, labels, features, tolerance=tolerance, stiffness=surface_stiffness,
                           attached=attached)
        if factor > 1 and refine > 0:
            fine = _coarse_grid(bone_index, body_mask, n_bones, 1, spacing_zyx)
            values = _harmonic(fine, labels, features, tolerance=tolerance,
                               stiffness=surface_stiffness, attached=attached,
                               initial=_upsample_rows(values, grid, fine), sweeps=refine)
            grid = fine
    else:
        values = _rbf(grid, labels, features, bone_index, centers=rbf_centers,
                      neighbors=rbf_neighbors, kernel=rbf_kernel, smoothing=rbf_smoothing)
        if attached is not None:
            region, linked = _contacts(grid, attached)
            values = _detached(values, linked[region])
    field = _outside_field(values, grid, sigma_mm=outside_sigma_mm)
    del values
    indices, weights = _assemble(field, grid, bone_index, max_influences)
    _keep_soft_tissue_blended(weights, bone_index < 0)
    return VoxelWeights(indices=indices, weights=weights, bones=list(names),
                        geometry=image_geometry(labels), method=method)


# ---------------------------------------------------------------------------- input checks
def _bone_index_map(label_array: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Index into ``skeleton.names`` of every voxel's bone, -1 off bone; shape (Z, Y, X) int16."""
    arr = np.asarray(label_array)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError("weights: the bone label map must hold integer labels")
        arr = arr.astype(np.int64)
    elif arr.dtype.kind not in "iub":
        raise InputError(f"weights: the bone label map has pixel type {arr.dtype}; labels are integers")
    if arr.size and arr.min() < 0:
        raise InputError("weights: the bone label map has negative labels")
    by_label = {lab: i for i, lab in enumerate(skeleton.labels[n] for n in skeleton.names)}
    present = np.unique(arr)
    unknown = [int(v) for v in present if v != 0 and int(v) not in by_label]
    if unknown:
        raise InputError(
            f"weights: the bone label map has labels {unknown[:10]} that are not bones of "
            f"{skeleton.source} (labels {sorted(by_label)})"
        )
    if not any(int(v) in by_label for v in present):
        raise InputError(f"weights: the bone label map has no voxel of any bone of {skeleton.source}")
    lut = np.full(int(present.max()) + 1, -1, dtype=np.int16)
    for lab, i in by_label.items():
        if lab < lut.size:
            lut[lab] = i
    return lut[arr]


def _surface_features(
    points: np.ndarray | None, weights: np.ndarray | None, n_bones: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Validated surface features: points (V, 3) and row-normalised weights (V, J)."""
    if points is None and weights is None:
        return None
    if points is None or weights is None:
        raise InputError("weights: 'surface_points' and 'surface_weights' must be given together")
    p = np.asarray(points, dtype=float)
    w = np.asarray(weights, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"weights: 'surface_points' must have shape (V, 3), got {p.shape}")
    if w.shape != (len(p), n_bones):
        raise InputError(
            f"weights: 'surface_weights' must have shape (V, J) = ({len(p)}, {n_bones}), got {w.shape}"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(w))):
        raise InputError("weights: the surface features have NaN or infinite values")
    if np.any(w < -1e-6):
        raise InputError("weights: 'surface_weights' has negative weights")
    w = np.clip(w, 0.0, None)
    total = w.sum(axis=1)
    if np.any(total <= 0):
        raise InputError(f"weights: {int(np.count_nonzero(total <= 0))} surface points have all-zero weights")
    if len(p) == 0:
        return None
    return p, w / total[:, None]


def _auto_factor(n_body: int, max_unknowns: int) -> int:
    f = 1
    while n_body > max_unknowns * f**3:
        f += 1
    return f


# ---------------------------------------------------------------------------- coarse grid
@dataclass(frozen=True)
class _Grid:
    """The solve grid: the full grid coarsened by ``factor`` (cells of factor**3 voxels).

    Weights are solved at the ``domain`` cells (body cells connected to a bone); a "row" is a
    domain cell's position in ``cells``.  Every cell knows its nearest domain cell (``nearest``,
    a row) and its distance to the domain (``distance``, mm).
    """

    factor: int
    fine_shape: tuple[int, int, int]
    shape: tuple[int, int, int]
    spacing: np.ndarray  # (3,) zyx, mm
    n_bones: int
    domain: np.ndarray  # (Zc, Yc, Xc) bool
    cells: np.ndarray  # (D,) flat indices of the domain cells
    fixed: np.ndarray  # (F,) rows of the domain cells that contain bone voxels
    composition: np.ndarray  # (F, J) bone fractions of those cells (rows sum to 1)
    nearest: np.ndarray  # (Zc, Yc, Xc) int32: row of the nearest domain cell
    distance: np.ndarray  # (Zc, Yc, Xc) float32: mm to the nearest domain cell

    def fine_index_of(self, flat: np.ndarray) -> np.ndarray:
        """Continuous fine (x, y, z) index of the centres of the given flat cells, shape (N, 3)."""
        zyx = np.stack(np.unravel_index(flat, self.shape), axis=-1).astype(float)
        return (zyx * self.factor + (self.factor - 1) / 2.0)[:, ::-1]


def _block_sum(mask: np.ndarray, f: int) -> np.ndarray:
    """Sum of ``mask`` over f x f x f blocks (zero-padded), shape ceil(shape / f)."""
    if f == 1:
        return mask.astype(np.float32)
    cs = [-(-n // f) for n in mask.shape]
    pad = [(0, c * f - n) for c, n in zip(cs, mask.shape, strict=True)]
    m = np.pad(mask.astype(np.float32), pad)
    return m.reshape(cs[0], f, cs[1], f, cs[2], f).sum(axis=(1, 3, 5))


def _coarse_grid(
    bone_index: np.ndarray, body_mask: np.ndarray, n_bones: int, f: int, spacing_zyx: np.ndarray
) -> _Grid:
    """The solve grid of factor ``f``: a cell is body when half its voxels are (or any is bone)."""
    shape = tuple(-(-n // f) for n in bone_index.shape)
    spacing = spacing_zyx * f
    zyx = np.nonzero(bone_index >= 0)
    flat = np.ravel_multi_index(tuple(c // f for c in zyx), shape)
    key = flat.astype(np.int64) * n_bones + bone_index[zyx]
    uniq, counts = np.unique(key, return_counts=True)
    fixed_cells, row_of_key = np.unique(uniq // n_bones, return_inverse=True)
    comp = np.zeros((len(fixed_cells), n_bones))
    np.add.at(comp, (row_of_key, uniq % n_bones), counts)
    comp /= comp.sum(axis=1, keepdims=True)
    body = _block_sum(body_mask, f) >= 0.5 * f**3
    body.ravel()[fixed_cells] = True
    # body cells in components that hold no bone have nothing to be harmonic about: they are
    # filled like the outside (nearest domain cell)
    comps, _ = ndi.label(body)
    reached = np.unique(comps.ravel()[fixed_cells])
    domain = np.isin(comps, reached[reached > 0])
    del comps, body
    cells = np.flatnonzero(domain)
    row = np.full(domain.size, -1, dtype=np.int64)
    row[cells] = np.arange(len(cells))
    dist, idx = ndi.distance_transform_edt(~domain, sampling=spacing, return_indices=True)
    nearest = row[np.ravel_multi_index(tuple(idx), shape)].astype(np.int32)
    return _Grid(factor=f, fine_shape=tuple(bone_index.shape), shape=shape,  # type: ignore[arg-type]
                 spacing=spacing, n_bones=n_bones, domain=domain, cells=cells,
                 fixed=row[fixed_cells], composition=comp, nearest=nearest,
                 distance=dist.astype(np.float32))


def _nearest_fixed(grid: _Grid, rows: np.ndarray) -> np.ndarray:
    """Composition of the bone cell nearest to each of the given domain rows, shape (N, J)."""
    lo = np.array([c.min() for c in np.unravel_index(grid.cells, grid.shape)])
    hi = np.array([c.max() + 1 for c in np.unravel_index(grid.cells, grid.shape)])
    not_fixed = np.ones(tuple(hi - lo), dtype=bool)
    fixed_zyx = np.unravel_index(grid.cells[grid.fixed], grid.shape)
    not_fixed[tuple(c - o for c, o in zip(fixed_zyx, lo, strict=True))] = False
    _, idx = ndi.distance_transform_edt(not_fixed, sampling=grid.spacing, return_indices=True)
    del not_fixed
    zyx = np.unravel_index(grid.cells[rows], grid.shape)
    local = tuple(c - o for c, o in zip(zyx, lo, strict=True))
    near_zyx = tuple(idx[a][local] + lo[a] for a in range(3))
    fixed_row = np.full(len(grid.cells), -1, dtype=np.int64)
    fixed_row[grid.fixed] = np.arange(len(grid.fixed))
    rows_of_near = np.searchsorted(grid.cells, np.ravel_multi_index(near_zyx, grid.shape))
    return grid.composition[fixed_row[rows_of_near]]


# ---------------------------------------------------------------------------- contacts
def _links(grid: _Grid) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """The stencil's links, per grid axis: (axis, p, q), the rows of the domain cells that are
    neighbours along that axis (q one cell further than p)."""
    row = np.full(grid.domain.shape, -1, dtype=np.int64)
    row.ravel()[grid.cells] = np.arange(len(grid.cells))
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(None, -1)
        hi[axis] = slice(1, None)
        p, q = row[tuple(lo)], row[tuple(hi)]
        both = (p >= 0) & (q >= 0)
        yield axis, p[both], q[both]


def _attachment(skeleton: Skeleton) -> np.ndarray:
    """(J, J) bool, ``skeleton.names`` order: bones whose soft tissue is attached where it
    touches: a bone and itself, its parent and its children (the bones it shares a joint with)."""
    position = {name: i for i, name in enumerate(skeleton.names)}
    attached = np.eye(len(position), dtype=bool)
    for bone in skeleton.bones:
        if bone.parent is not None:
            i, j = position[bone.name], position[bone.parent]
            attached[i, j] = attached[j, i] = True
    return attached


def _regions(grid: _Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone of every domain row, its distance (mm) to the nearest bone cell and to the nearest
    cell off the domain (the skin, or the edge of the field of view), each of shape (D,).

    A row's bone is the region of its nearest bone cell, grown through the domain (a watershed
    of the distance to the bone cells, the bone cells its markers, a cell's marker its largest
    bone), so that every bone's region is connected to the bone."""
    zyx = np.unravel_index(grid.cells, grid.shape)
    lo = np.array([c.min() for c in zyx]) - 1  # one cell of margin: off the domain
    shape = tuple(int(c.max()) - int(o) + 2 for c, o in zip(zyx, lo, strict=True))
    local = tuple(c - o for c, o in zip(zyx, lo, strict=True))
    domain = np.zeros(shape, dtype=bool)
    domain[local] = True
    markers = np.zeros(shape, dtype=np.int32)
    fixed = tuple(c[grid.fixed] for c in local)
    markers[fixed] = np.argmax(grid.composition, axis=1).astype(np.int32) + 1
    to_bone = ndi.distance_transform_edt(markers == 0, sampling=grid.spacing).astype(np.float32)
    # every domain cell is reached: the domain is the face-connected components that hold bone
    grown = watershed(to_bone, markers, mask=domain, connectivity=1)
    del markers
    to_skin = ndi.distance_transform_edt(domain, sampling=grid.spacing).astype(np.float32)
    return grown[local].astype(np.int64) - 1, to_bone[local], to_skin[local]


def _contacts(grid: _Grid, attached: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The domain rows' bones (:func:`_regions`) and the (J, J) bool pairs of bones whose tissue
    is linked: bones that share a joint (``attached``), and bones whose regions meet deep in the
    body (the tissue between a radius and an ulna).  Two bones that share no joint and whose
    regions meet only near the skin are in contact (two adducted fingers pressed together), and
    two whose regions do not meet are apart: neither is linked.

    The meeting of two regions is a contact when its deepest link (distance to the skin) lies
    less deep than ``_CONTACT_DEPTH`` times the median distance of its links to the bones: about
    1 for two fingers' flesh pressed together (a thin layer, as far from the skin as from the
    bones), 3 or more between a radius and an ulna (a few mm apart, deep in the forearm)."""
    region, to_bone, to_skin = _regions(grid)
    n = grid.n_bones
    keys, skin, bone = [], [], []
    for _, p, q in _links(grid):
        a, b = region[p], region[q]
        meet = ~attached[a, b]
        p, q, a, b = p[meet], q[meet], a[meet], b[meet]
        keys.append(np.minimum(a, b) * n + np.maximum(a, b))
        skin.append(0.5 * (to_skin[p] + to_skin[q]))
        bone.append(0.5 * (to_bone[p] + to_bone[q]))
    key, depth, reach = np.concatenate(keys), np.concatenate(skin), np.concatenate(bone)
    linked = attached.copy()
    for k in np.unique(key):
        here = key == k
        if depth[here].max() >= _CONTACT_DEPTH * np.median(reach[here]):
            linked[k // n, k % n] = linked[k % n, k // n] = True
    return region, linked


def _detached(values: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """``values`` (N, J) without the weights that ``allowed`` (N, J bool) forbids, renormalised;
    a row that would be left with nothing keeps its values."""
    kept = np.where(allowed, values, 0.0)
    total = kept.sum(axis=1, keepdims=True)
    empty = total[:, 0] <= 1e-12
    kept[empty] = values[empty]
    total[empty] = 1.0
    return (kept / total).astype(values.dtype)


# ---------------------------------------------------------------------------- harmonic
def _harmonic(
    grid: _Grid,
    reference: sitk.Image,
    features: tuple[np.ndarray, np.ndarray] | None,
    *,
    tolerance: float,
    stiffness: float,
    attached: np.ndarray | None = None,
    initial: np.ndarray | None = None,
    sweeps: int = 0,
) -> np.ndarray:
    """Harmonic weights at the domain cells, shape (D, J) float32, rows summing to 1.

    With ``attached`` ((J, J) bool, :func:`_attachment`) the stencil has no link between the
    regions of two bones whose tissue is not linked (:func:`_contacts`: a contact), and a
    surface feature drops its weights of the bones not linked to its cell's region.  With
    ``initial`` (D, J) and ``sweeps`` > 0 the system is not solved but relaxed: that many
    weighted-Jacobi sweeps from ``initial`` (the refinement of a coarse solution).
    """
    n_dom = len(grid.cells)
    is_fixed = np.zeros(n_dom, dtype=bool)
    is_fixed[grid.fixed] = True
    out = np.zeros((n_dom, grid.n_bones), dtype=np.float32)
    out[grid.fixed] = grid.composition
    free = np.flatnonzero(~is_fixed)
    n_free = len(free)
    if n_free == 0:
        return out
    uid = np.full(n_dom, -1, dtype=np.int64)
    uid[free] = np.arange(n_free)
    fid = np.full(n_dom, -1, dtype=np.int64)
    fid[grid.fixed] = np.arange(len(grid.fixed))
    region, linked = _contacts(grid, attached) if attached is not None else (None, None)

    diag = np.zeros(n_free)
    rows, cols, vals = [], [], []
    b_rows, b_cols, b_vals = [], [], []
    for axis, p, q in _links(grid):
        c = 1.0 / grid.spacing[axis] ** 2
        if region is not None:  # no link across a contact
            across = linked[region[p], region[q]]
            p, q = p[across], q[across]
        for a, b in ((p, q), (q, p)):
            fa = ~is_fixed[a]
            diag += np.bincount(uid[a[fa]], minlength=n_free) * c
            ff = fa & ~is_fixed[b]
            rows.append(uid[a[ff]])
            cols.append(uid[b[ff]])
            vals.append(np.full(int(np.count_nonzero(ff)), -c))
            fx = fa & is_fixed[b]
            b_rows.append(uid[a[fx]])
            b_cols.append(fid[b[fx]])
            b_vals.append(np.full(int(np.count_nonzero(fx)), c))
    coupling = sp.csr_matrix(
        (np.concatenate(b_vals), (np.concatenate(b_rows), np.concatenate(b_cols))),
        shape=(n_free, len(grid.fixed)),
    )
    rhs = np.asarray(coupling @ grid.composition)
    if features is not None:
        cells, targets = _feature_rows(grid, reference, features)
        keep = ~is_fixed[cells]
        if region is not None:  # (a feature of the finger beside this one's region is dropped)
            allowed = linked[region[cells]]
            keep &= np.any(allowed & (targets > 0), axis=1)
            targets = _detached(targets, allowed)
        if np.any(keep):
            lam = stiffness * 2.0 * float(np.sum(1.0 / grid.spacing**2))
            np.add.at(diag, uid[cells[keep]], lam)
            rhs[uid[cells[keep]]] += lam * targets[keep]
    n = np.arange(n_free)
    matrix = sp.csr_matrix(
        (np.concatenate([*vals, diag]), (np.concatenate([*rows, n]), np.concatenate([*cols, n]))),
        shape=(n_free, n_free),
    )
    # a free cell whose every neighbour is off the domain has a zero row: give it an identity
    # row (its value is then 0 and it is replaced by the nearest bone's below)
    lonely = diag == 0
    if np.any(lonely):
        matrix = matrix + sp.diags(lonely.astype(float))
    if initial is not None and sweeps > 0:
        # weighted Jacobi (omega 6/7, the smoothing optimum of the 3-D 7-point stencil): unlike
        # Gauss-Seidel it does not depend on the voxel order, so mirror symmetry is kept
        guess = np.asarray(initial, dtype=np.float32)[free]
        solution = _jacobi(matrix, rhs.astype(np.float32), guess, sweeps)
    else:
        precondition = _amg_preconditioner(matrix)
        guess = _nearest_fixed(grid, free)
        solution = np.zeros((n_free, grid.n_bones))
        for j in range(grid.n_bones):
            if np.any(rhs[:, j]):
                solution[:, j] = _pcg(matrix, rhs[:, j], guess[:, j], precondition,
                                      tolerance=tolerance, maxiter=500)
    solution = np.clip(solution, 0.0, 1.0)
    total = solution.sum(axis=1, keepdims=True)
    bad = total[:, 0] <= 1e-12
    solution[bad] = guess[bad]
    total[bad] = 1.0
    out[free] = solution / total
    return out


def _jacobi(matrix: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray, sweeps: int) -> np.ndarray:
    """``sweeps`` weighted-Jacobi (omega 6/7) sweeps of ``matrix x = rhs`` for all columns at once.

    Shapes: ``rhs`` and ``x0`` (n, J) float32; returns (n, J) float32.
    """
    a = sp.csr_matrix(matrix)
    x = np.ascontiguousarray(x0, dtype=np.float32)
    y = np.empty_like(x)
    for _ in range(sweeps):
        _jacobi_sweep(a.indptr, a.indices, a.data.astype(np.float32), np.ascontiguousarray(rhs), x, y)
        x, y = y, x
    return x


@numba.njit(parallel=True, cache=True)
def _jacobi_sweep(indptr, indices, data, rhs, x, out):  # pragma: no cover - numba
    n, nj = x.shape
    for i in numba.prange(n):
        diag = np.float32(0.0)
        for j in range(nj):
            out[i, j] = rhs[i, j]
        for p in range(indptr[i], indptr[i + 1]):
            c = indices[p]
            if c == i:
                diag += data[p]
            else:
                for j in range(nj):
                    out[i, j] -= data[p] * x[c, j]
        step = np.float32(6.0 / 7.0)
        for j in range(nj):
            out[i, j] = x[i, j] + step * (out[i, j] / diag - x[i, j])


def _upsample_rows(values: np.ndarray, coarse: _Grid, fine: _Grid) -> np.ndarray:
    """Trilinear interpolation of coarse domain values at the fine grid's domain cells, (D_f, J).

    Corners off the coarse domain take their nearest domain cell's values.
    """
    zyx = np.unravel_index(fine.cells, fine.shape)
    out = np.zeros((len(fine.cells), coarse.n_bones), dtype=np.float32)
    taps = [_linear_axis(n, c, coarse.factor)
            for n, c in zip(fine.shape, coarse.shape, strict=True)]
    lo = [t[0][i] for t, i in zip(taps, zyx, strict=True)]
    hi = [t[1][i] for t, i in zip(taps, zyx, strict=True)]
    frac = [t[2][i] for t, i in zip(taps, zyx, strict=True)]
    for corner in range(8):
        bits = [(corner >> a) & 1 for a in range(3)]
        w = np.ones(len(fine.cells), dtype=np.float32)
        idx = []
        for a in range(3):
            w *= frac[a] if bits[a] else 1.0 - frac[a]
            idx.append(hi[a] if bits[a] else lo[a])
        out += w[:, None] * values[coarse.nearest[tuple(idx)]]
    return out


def _amg_preconditioner(matrix: sp.csr_matrix):
    """One V-cycle of a pyamg smoothed-aggregation hierarchy, as a function of the residual.

    The hierarchy's operators are converted to CSR (pyamg's BSR Gauss-Seidel with 1x1 blocks is
    an order of magnitude slower), the prolongation smoother's weight is local (no eigenvalue
    estimate) and the coarsest level is solved by sparse LU: nothing calls multi-threaded
    BLAS/LAPACK, which stalls when the cores are shared.
    """
    import pyamg
    from scipy.sparse.linalg import splu

    smoother = ("gauss_seidel", {"sweep": "symmetric"})
    ml = pyamg.smoothed_aggregation_solver(
        matrix, symmetry="symmetric", max_coarse=500, smooth=("jacobi", {"weighting": "local"}),
        presmoother=smoother, postsmoother=smoother,
    )
    levels = ml.levels
    ops = [(sp.csr_matrix(lv.A), sp.csr_matrix(lv.P), sp.csr_matrix(lv.R), lv.presmoother,
            lv.postsmoother) for lv in levels[:-1]]
    coarse = splu(sp.csc_matrix(levels[-1].A))

    def cycle(level: int, b: np.ndarray) -> np.ndarray:
        if level == len(ops):
            return coarse.solve(b)
        a, p, r, pre, post = ops[level]
        x = np.zeros_like(b)
        pre(a, x, b)
        x += p @ cycle(level + 1, r @ (b - a @ x))
        post(a, x, b)
        return x

    return lambda residual: cycle(0, residual)


def _pcg(matrix: sp.csr_matrix, b: np.ndarray, x0: np.ndarray, precondition, *, tolerance: float,
         maxiter: int) -> np.ndarray:
    """Preconditioned conjugate gradients to a relative residual ``tolerance``; shape (n,)."""
    x = x0.astype(float, copy=True)
    r = b - matrix @ x
    limit = tolerance * (float(np.sqrt((b * b).sum())) or 1.0)
    z = precondition(r)
    p = z.copy()
    rz = float((r * z).sum())
    for _ in range(maxiter):
        if float(np.sqrt((r * r).sum())) <= limit:
            break
        q = matrix @ p
        alpha = rz / float((p * q).sum())
        x += alpha * p
        r -= alpha * q
        z = precondition(r)
        rz_next = float((r * z).sum())
        p = z + (rz_next / rz) * p
        rz = rz_next
    return x


def _feature_rows(
    grid: _Grid, reference: sitk.Image, features: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Domain rows nearest to the surface points and the mean weights of the points per row.

    Points off the grid or more than two coarse cells from the domain are dropped.
    """
    points, weights = features
    ijk = apply_matrix(physical_to_index_matrix(reference), points)[:, ::-1]  # zyx, fine
    c = np.rint((ijk - (grid.factor - 1) / 2.0) / grid.factor).astype(np.int64)
    inside = np.all((c >= 0) & (c < np.array(grid.shape)), axis=1)
    c, weights = c[inside], weights[inside]
    cz, cy, cx = c.T
    near = grid.distance[cz, cy, cx] <= 2.0 * float(grid.spacing.max())
    rows = grid.nearest[cz, cy, cx][near].astype(np.int64)
    weights = weights[near]
    uniq, inv = np.unique(rows, return_inverse=True)
    sums = np.zeros((len(uniq), weights.shape[1]))
    np.add.at(sums, inv, weights)
    return uniq, sums / np.bincount(inv)[:, None]


# ---------------------------------------------------------------------------- RBF
def _rbf(
    grid: _Grid,
    reference: sitk.Image,
    features: tuple[np.ndarray, np.ndarray] | None,
    bone_index: np.ndarray,
    *,
    centers: int,
    neighbors: int | None,
    kernel: str,
    smoothing: float,
) -> np.ndarray:
    """RBF-interpolated weights at the domain cells, clipped and renormalised; (D, J) float32."""
    from scipy.interpolate import RBFInterpolator

    to_phys = index_to_physical_matrix(reference)
    zyx = np.argwhere(_iso_surface(bone_index))
    bone_of = bone_index[tuple(zyx.T)]
    rng = np.random.default_rng(_SEED)
    n_feat = 0 if features is None else len(features[0])
    budget = max(int(centers) - min(n_feat, int(centers) // 2), grid.n_bones)
    pick = _stratified(bone_of, grid.n_bones, budget, rng)
    pts = apply_matrix(to_phys, zyx[pick][:, ::-1].astype(float))
    vals = np.eye(grid.n_bones)[bone_of[pick]]
    if features is not None:
        take = rng.permutation(n_feat)[: max(int(centers) - len(pts), 0)]
        pts = np.concatenate([pts, features[0][take]])
        vals = np.concatenate([vals, features[1][take]])
    # duplicate points make the system singular
    pts, first = np.unique(np.round(pts, 6), axis=0, return_index=True)
    vals = vals[first]
    interp = RBFInterpolator(pts, vals, kernel=kernel, smoothing=smoothing, neighbors=neighbors)

    n_dom = len(grid.cells)
    out = np.zeros((n_dom, grid.n_bones), dtype=np.float32)
    is_fixed = np.zeros(n_dom, dtype=bool)
    is_fixed[grid.fixed] = True
    free = np.flatnonzero(~is_fixed)
    chunk = max(1, 2_000_000 // max(len(pts), 1))
    for start in range(0, len(free), chunk):
        rows = free[start:start + chunk]
        w = np.clip(interp(apply_matrix(to_phys, grid.fine_index_of(grid.cells[rows]))), 0.0, 1.0)
        total = w.sum(axis=1, keepdims=True)
        bad = total[:, 0] <= 1e-6
        if np.any(bad):
            w[bad] = _nearest_fixed(grid, rows[bad])
            total[bad] = 1.0
        out[rows] = w / total
    out[grid.fixed] = grid.composition
    return out


def _iso_surface(bone_index: np.ndarray) -> np.ndarray:
    """Bone voxels with a 6-neighbour of another label (or on the grid's faces), (Z, Y, X) bool."""
    padded = np.pad(bone_index, 1, constant_values=-2)
    inner = padded[1:-1, 1:-1, 1:-1]
    surface = np.zeros(bone_index.shape, dtype=bool)
    for axis in range(3):
        for shift in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[axis] = slice(shift, shift + bone_index.shape[axis])
            surface |= padded[tuple(sl)] != inner
    return surface & (bone_index >= 0)


def _stratified(bone_of: np.ndarray, n_bones: int, budget: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of a random subsample of at most ``budget`` points in which every bone keeps some."""
    counts = np.bincount(bone_of, minlength=n_bones)
    if counts.sum() <= budget:
        return np.arange(len(bone_of))
    share = np.maximum(np.floor(budget * counts / counts.sum()), np.minimum(counts, 8)).astype(int)
    picks = []
    for j in np.flatnonzero(counts):
        members = np.flatnonzero(bone_of == j)
        picks.append(rng.choice(members, size=min(share[j], len(members)), replace=False))
    return np.sort(np.concatenate(picks))


# ---------------------------------------------------------------------------- outside, assembly
@dataclass(frozen=True)
class _Field:
    """Weights on the whole grid without a dense (cells x bones) array.

    The weight of a solve cell ``c`` is ``(1 - alpha[c]) * values[nearest[c]] + alpha[c] * far``
    where ``far`` is a Gaussian-smoothed copy of the nearest-domain-cell extension held on a
    grid coarser by ``far_factor`` (fine voxels per far cell) and ``alpha`` rises from 0 at the
    domain to 1 a few ``sigma`` away.
    """

    values: np.ndarray  # (D, J) float32
    nearest: np.ndarray  # (Zc, Yc, Xc) int32
    alpha: np.ndarray  # (Zc, Yc, Xc) float32
    far: np.ndarray  # (Zf, Yf, Xf, J) float32
    far_factor: int


def _outside_field(values: np.ndarray, grid: _Grid, *, sigma_mm: float | None, max_far_cells: int = 400_000) -> _Field:
    """Extend the domain's weights to the whole grid, smoothly away from the skin."""
    n_cells = int(np.prod(grid.shape))
    m = 1
    while n_cells > max_far_cells * m**3:
        m += 1
    g = grid.factor * m
    far_shape = tuple(-(-n // g) for n in grid.fine_shape)
    far_spacing = grid.spacing * m
    sigma = 2.0 * float(far_spacing.max()) if sigma_mm is None else float(sigma_mm)
    # far cell centres -> the solve cells they fall in -> nearest domain row
    axes = [np.clip(np.rint((np.arange(nf) * g + (g - 1) / 2.0 - (grid.factor - 1) / 2.0)
                            / grid.factor).astype(np.int64), 0, nc - 1)
            for nf, nc in zip(far_shape, grid.shape, strict=True)]
    near = grid.nearest[np.ix_(*axes)]
    far = values[near]
    if sigma > 0 and not np.all(grid.domain):
        for j in range(grid.n_bones):
            if np.any(far[..., j]):
                far[..., j] = ndi.gaussian_filter(far[..., j], sigma / far_spacing, mode="nearest",
                                                  truncate=3.0)
        far /= far.sum(axis=-1, keepdims=True)
        ramp = np.clip(grid.distance / (2.0 * sigma), 0.0, 1.0)
        alpha = (ramp * ramp * (3.0 - 2.0 * ramp)).astype(np.float32)  # smoothstep
    else:
        alpha = np.zeros(grid.shape, dtype=np.float32)
    return _Field(values=np.ascontiguousarray(values, dtype=np.float32), nearest=grid.nearest,
                  alpha=alpha, far=np.ascontiguousarray(far, dtype=np.float32), far_factor=g)


def _linear_axis(n_fine: int, n_coarse: int, f: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear-interpolation taps from coarse cell centres to fine voxels along one axis."""
    u = np.clip((np.arange(n_fine) - (f - 1) / 2.0) / f, 0.0, n_coarse - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_coarse - 1)
    return i0, i1, (u - i0).astype(np.float32)


def _assemble(field: _Field, grid: _Grid, bone_index: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Trilinear upsampling to the full grid, one-hot bones, top-``k``, renormalised.

    Returns
    -------
    indices : ndarray of shape (Z, Y, X, k), uint8
    weights : ndarray of shape (Z, Y, X, k), float32
    """
    taps = [_linear_axis(n, c, grid.factor) for n, c in zip(grid.fine_shape, grid.shape, strict=True)]
    far_taps = [_linear_axis(n, c, field.far_factor)
                for n, c in zip(grid.fine_shape, field.far.shape[:3], strict=True)]
    indices = np.empty((*grid.fine_shape, k), dtype=np.uint8)
    weights = np.empty((*grid.fine_shape, k), dtype=np.float32)
    _assemble_kernel(field.values, field.nearest, field.alpha, field.far,
                     tuple(taps), tuple(far_taps), np.ascontiguousarray(bone_index), indices, weights)
    return indices, weights


@numba.njit(parallel=True, cache=True)
def _assemble_kernel(values, nearest, alpha, far, taps, far_taps, bone_index, indices, weights):  # pragma: no cover - numba
    nz, ny, nx, k = indices.shape
    nj = values.shape[1]
    z0, z1, tz = taps[0]
    y0, y1, ty = taps[1]
    x0, x1, tx = taps[2]
    fz0, fz1, ftz = far_taps[0]
    fy0, fy1, fty = far_taps[1]
    fx0, fx1, ftx = far_taps[2]
    for z in numba.prange(nz):
        acc = np.empty(nj, dtype=np.float32)
        for y in range(ny):
            for x in range(nx):
                b = bone_index[z, y, x]
                if b >= 0:
                    for s in range(k):
                        indices[z, y, x, s] = b
                        weights[z, y, x, s] = 0.0
                    weights[z, y, x, 0] = 1.0
                    continue
                acc[:] = 0.0
                far_share = 0.0
                for cz in range(2):
                    wz = tz[z] if cz else 1.0 - tz[z]
                    iz = z1[z] if cz else z0[z]
                    for cy in range(2):
                        wy = wz * (ty[y] if cy else 1.0 - ty[y])
                        iy = y1[y] if cy else y0[y]
                        for cx in range(2):
                            w = wy * (tx[x] if cx else 1.0 - tx[x])
                            if w <= 0.0:
                                continue
                            ix = x1[x] if cx else x0[x]
                            a = alpha[iz, iy, ix]
                            far_share += w * a
                            r = nearest[iz, iy, ix]
                            wn = w * (1.0 - a)
                            for j in range(nj):
                                acc[j] += wn * values[r, j]
                if far_share > 0.0:
                    for cz in range(2):
                        wz = ftz[z] if cz else 1.0 - ftz[z]
                        iz = fz1[z] if cz else fz0[z]
                        for cy in range(2):
                            wy = wz * (fty[y] if cy else 1.0 - fty[y])
                            iy = fy1[y] if cy else fy0[y]
                            for cx in range(2):
                                w = far_share * wy * (ftx[x] if cx else 1.0 - ftx[x])
                                if w <= 0.0:
                                    continue
                                ix = fx1[x] if cx else fx0[x]
                                for j in range(nj):
                                    acc[j] += w * far[iz, iy, ix, j]
                total = 0.0
                best = 0
                for s in range(k):
                    m = -1.0
                    arg = 0
                    for j in range(nj):
                        if acc[j] > m:
                            m = acc[j]
                            arg = j
                    if s == 0:
                        best = arg
                    if m < _CUTOFF:  # no further bone: the slot points at the best one
                        indices[z, y, x, s] = best
                        weights[z, y, x, s] = 0.0
                        continue
                    indices[z, y, x, s] = arg
                    weights[z, y, x, s] = m
                    total += m
                    acc[arg] = -1.0
                if total <= 0.0:  # cannot happen for convex fields; keep the voxel valid anyway
                    weights[z, y, x, 0] = 1.0
                    total = 1.0
                for s in range(k):
                    weights[z, y, x, s] = weights[z, y, x, s] / total


def _one_hot(weights: np.ndarray) -> np.ndarray:
    """Whether each voxel's weights (..., K) are one-hot, as the deform stage tests it."""
    top = weights.max(axis=-1)
    return (top >= 1.0 - _ONE_HOT_EPS) & (weights.sum(axis=-1) - top <= _ONE_HOT_EPS)


def _keep_soft_tissue_blended(weights: np.ndarray, soft: np.ndarray) -> None:
    """Give every ``soft`` voxel whose weights (Z, Y, X, K; slots by decreasing weight) are
    one-hot the second weight ``_SOFT_FLOOR`` in place (the module docstring says why); the
    slot keeps its bone (the best one again where the voxel has no other)."""
    if weights.shape[-1] < 2:
        return  # one slot: every voxel is one bone's
    fix = soft & _one_hot(weights)
    weights[fix, 0] = np.float32(1.0 - _SOFT_FLOOR)
    weights[fix, 1] = np.float32(_SOFT_FLOOR)
    weights[fix, 2:] = 0.0


# ============================================================================ the store
def dense_weights(weights: VoxelWeights, *, bones: Sequence[str] | None = None) -> np.ndarray:
    """Full weight per bone for every voxel.

    Parameters
    ----------
    weights : VoxelWeights
    bones : sequence of str, optional
        The bones to return (default all, in ``weights.bones`` order); one bone of a large
        volume costs one (Z, Y, X) float32 array instead of J of them.

    Returns
    -------
    ndarray of shape (Z, Y, X, len(bones)), float32
    """
    names = list(weights.bones) if bones is None else list(bones)
    unknown = [b for b in names if b not in weights.bones]
    if unknown:
        raise InputError(f"dense_weights: unknown bones {unknown} (bones: {weights.bones})")
    out = np.zeros((*weights.shape, len(names)), dtype=np.float32)
    for c, name in enumerate(names):
        j = weights.bones.index(name)
        # unused slots hold weight 0, so summing every slot that names bone j is exact
        out[..., c] = np.sum(np.where(weights.indices == j, weights.weights, 0.0), axis=-1)
    return out


def sharpen_weights(weights: VoxelWeights, power: float) -> VoxelWeights:
    """The weights raised to ``power`` and renormalised per voxel (a new object).

    ``power > 1`` narrows the blend zones (a voxel that is 0.8 / 0.2 between two bones becomes
    0.94 / 0.06 with power 2); one-hot voxels, the bones of every voxel, the bounds [0, 1] and the
    sums to 1 are kept, and sharpening twice composes (``p`` then ``q`` is ``p * q``).  A voxel
    that was not one-hot (not bone) does not become one-hot: its second weight is kept at least
    ``_SOFT_FLOOR`` (4e-6; the module docstring says why).  Composition holds to that floor, but
    ``1 / weights.sharpness`` gives back the weights as computed only where sharpening had not
    pushed a voxel down to it (by 8, every voxel whose second weight was below about 0.18 of its
    first): to calibrate again, compute the weights again.

    Raises
    ------
    InputError
        If ``power`` is not a finite number > 0.
    """
    _check_sharpness(power, least=0.0)
    if power == 1:
        return replace(weights)
    w = np.asarray(weights.weights, dtype=np.float64) ** float(power)
    total = w.sum(axis=-1, keepdims=True)
    out = np.divide(w, total, out=np.zeros_like(w), where=total > 0).astype(np.float32)
    _keep_soft_tissue_blended(out, ~_one_hot(np.asarray(weights.weights)))
    return replace(weights, weights=out, sharpness=float(weights.sharpness) * float(power))


def calibrate_sharpness(
    base: sitk.Image,
    weights: VoxelWeights,
    poses: Sequence[tuple[sitk.Image, Mapping[str, np.ndarray]]],
    *,
    body: sitk.Image | None = None,
    candidates: Sequence[float] = SHARPNESS_CANDIDATES,
    limit: float = SHARPNESS_LIMIT,
    smoothing_mm: float = 1.0,
    max_voxels: int = 2_000_000,
) -> tuple[float, dict[float, float]]:
    """The sharpness (:func:`sharpen_weights` power) that best reposes the base scan onto the
    subject's other scanned poses.

    The score is ``reposed/<pose>.json``'s smoothed NCC
    (:func:`volpipe.evaluate.compare_to_scan`): for every candidate power and pose, the base scan
    is deformed by the volume SSD with the pose's registered bone transforms onto the pose
    scan's grid (voxels without a pre-image hold the air level,
    :func:`volpipe.segment.air_level`), smoothed by a ``smoothing_mm`` Gaussian, and compared
    with the equally smoothed scan by normalised cross-correlation over the whole field of view.
    A scan of more than ``max_voxels`` voxels is compared on its grid coarsened by an integer
    factor; the base scan is then first smoothed by half the coarse spacing, and the pose scan by
    that and ``smoothing_mm`` together, so that neither aliases.  The power with the largest mean
    NCC over the poses wins (the smallest among equals).  While the largest power tried wins, the
    search goes on to the next one of the sequence 1, 1.5, 2, 3, 4, 6, 8, 12, ... (each power of 2
    and 1.5 times it) up to ``limit``, so the answer is not capped by the candidates.

    Parameters
    ----------
    base : SimpleITK.Image
        Base-pose scan (the weights' grid).
    weights : VoxelWeights
        Weights as computed (any sharpness: candidates multiply it).
    poses : sequence of (SimpleITK.Image, mapping of str to ndarray (4, 4))
        Each other pose's scan and its registered base -> pose bone transforms.
    body : SimpleITK.Image, optional
        The base scan's body mask (:func:`volpipe.deform.deform_volume`'s ``body``; by default
        :func:`volpipe.segment.body_mask`'s).
    candidates : sequence of float
        Powers to try first (each >= 1).
    limit : float
        Largest power the search goes on to (no further than the largest candidate when smaller).
    smoothing_mm : float
        Gaussian standard deviation applied to both scans.
    max_voxels : int
        Largest comparison grid per pose.

    Returns
    -------
    (float, dict of float to float)
        The chosen power, and the mean NCC of every candidate.

    Raises
    ------
    InputError
        If there is no pose to compare with, or a candidate is not >= 1.
    """
    from volpipe import deform
    from volpipe.evaluate import ncc
    from volpipe.segment import air_level, body_mask

    if not poses:
        raise InputError("calibrate_sharpness: no scanned pose besides the base to calibrate on")
    if not len(candidates):
        raise InputError("calibrate_sharpness: no candidate power to try")
    for c in (*candidates, limit):
        _check_sharpness(c)
    if body is None:
        body = body_mask(base)
    grids = [_coarse_reference(scan, int(max_voxels)) for scan, _ in poses]
    # on a coarsened grid, a Gaussian of half its spacing keeps both scans from aliasing
    aliasing = max([0.0] + [0.5 * max(g.GetSpacing()) for (scan, _), g in zip(poses, grids, strict=True)
                            if g is not scan])
    rest = sitk.Cast(base, sitk.sitkFloat32)
    if aliasing > 0:
        rest = sitk.SmoothingRecursiveGaussian(rest, aliasing)
    air = air_level(base, body)
    prepared = []
    for (scan, transforms), grid in zip(poses, grids, strict=True):
        scan_s = sitk.SmoothingRecursiveGaussian(sitk.Cast(scan, sitk.sitkFloat32),
                                                 float(np.hypot(smoothing_mm, aliasing)))
        target = sitk.GetArrayFromImage(sitk.Resample(scan_s, grid, sitk.Transform(), sitk.sitkLinear, air))
        prepared.append((grid, target, transforms))

    def score(power: float) -> float:
        sharp = sharpen_weights(weights, power)
        values = []
        for grid, target, transforms in prepared:
            moved = deform.deform_volume(rest, sharp, transforms, reference=grid, body=body, default=air).image
            moved_s = sitk.SmoothingRecursiveGaussian(moved, float(smoothing_mm))
            values.append(ncc(sitk.GetArrayViewFromImage(moved_s), target))
        return float(np.mean(values))

    scores = {float(c): score(float(c)) for c in candidates}
    best = max(sorted(scores), key=lambda c: (scores[c], -c))
    while best == max(scores) and _next_sharpness(best) <= limit:
        power = _next_sharpness(best)
        scores[power] = score(power)
        best = max(sorted(scores), key=lambda c: (scores[c], -c))
    return best, scores


def _next_sharpness(power: float) -> float:
    """The power after ``power`` in the sequence 1, 1.5, 2, 3, 4, 6, ... (2^k and 1.5 * 2^k)."""
    octave = 2.0 ** np.floor(np.log2(power))
    return float(1.5 * octave if power < 1.5 * octave else 2.0 * octave)


def _check_sharpness(power: Any, *, least: float = 1.0) -> None:
    if (isinstance(power, bool) or not isinstance(power, (int, float)) or not np.isfinite(power)
            or power < least or power <= 0):
        raise InputError(f"weights sharpness must be a number >= {least:g} (and > 0), got {power!r}")


def _coarse_reference(image: sitk.Image, max_voxels: int) -> sitk.Image:
    """An empty grid over ``image``'s field of view, coarsened by the smallest integer factor that
    leaves at most ``max_voxels`` voxels (``image``'s own grid when it already does)."""
    size = np.asarray(image.GetSize(), dtype=float)
    factor = 1
    while np.prod(np.ceil(size / factor)) > max(1, max_voxels):
        factor += 1
    if factor == 1:
        return image
    grid = sitk.Image([int(n) for n in np.ceil(size / factor)], sitk.sitkUInt8)
    grid.SetSpacing([s * factor for s in image.GetSpacing()])
    grid.SetDirection(image.GetDirection())
    # the coarse voxel centres sit at the centres of factor^3 fine voxels
    shift = np.asarray(image.GetDirection()).reshape(3, 3) @ (np.asarray(image.GetSpacing()) * (factor - 1) / 2)
    grid.SetOrigin(tuple(np.asarray(image.GetOrigin()) + shift))
    return grid


def weight_store_compressors(array: str) -> list[Any]:
    """Compressors of the ``weights.zarr`` array ``array`` (``indices`` or ``weights``).

    zstd for the bone indices (long runs of one bone: about 150 times smaller), blosc lz4 with
    byte shuffle for the float weights, which decodes about twice as fast as zstd and is smaller
    too (the chunked SSD decodes the store tile by tile, many times over a large volume).
    """
    from zarr.codecs import BloscCodec, ZstdCodec

    if array == "indices":
        return [ZstdCodec(level=0)]
    if array == "weights":
        return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]
    raise ValueError(f"weights.zarr has no array {array!r} (it has 'indices' and 'weights')")


def write_weights(weights: VoxelWeights, path: str | os.PathLike[str], *, chunks: int = 64,
                  extra_attrs: Mapping[str, Any] | None = None) -> Path:
    """Write ``weights`` as a zarr v3 group, atomically (temporary store beside ``path``, renamed).

    Parameters
    ----------
    weights : VoxelWeights
    path : path-like
        Destination store (a directory, ``weights.zarr``); an existing one is replaced.
    chunks : int
        Spatial chunk edge; chunks are (chunks, chunks, chunks, K), clipped to the shape.
    extra_attrs : mapping, optional
        More JSON-serialisable attributes (e.g. the sharpness calibration's figures).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    import zarr

    _check_weights(weights, f"weights to write to {path}")
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise InputError(f"write_weights: 'chunks' must be a positive integer, got {chunks!r}")
    k = weights.max_influences
    chunk_shape = tuple(min(chunks, n) for n in weights.shape) + (k,)
    attrs = {
        "space": SPACE,
        "bones": list(weights.bones),
        "joints": list(weights.bones),
        "method": weights.method,
        "sharpness": float(weights.sharpness),
        "geometry": json.loads(json.dumps(weights.geometry, default=float)),
        "max_influences": k,
        **json.loads(json.dumps(dict(extra_attrs or {}), default=float)),
    }
    with atomic_path(path, directory=True) as tmp:
        group = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        for name, data in (("indices", weights.indices), ("weights", weights.weights)):
            arr = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunk_shape,
                                     fill_value=0, compressors=weight_store_compressors(name))
            arr[...] = data
        group.attrs.update(attrs)  # last: a store without attrs is visibly incomplete
    return Path(path)


def read_weights(path: str | os.PathLike[str]) -> VoxelWeights:
    """Read a ``weights.zarr`` store written by :func:`write_weights`.

    Raises
    ------
    InputError
        Naming the store, if it is missing, not a zarr group, lacks an array or attribute, has
        inconsistent shapes, bone indices out of range, or weights not summing to 1.
    """
    import zarr

    p = Path(path)
    what = f"weights store {p}"
    if not p.exists():
        raise InputError(f"{what} not found")
    try:
        group = zarr.open_group(store=str(p), mode="r")
        attrs = dict(group.attrs)
    except Exception as exc:  # zarr raises many types for a damaged store
        raise InputError(f"{what} is not a readable zarr group: {exc}") from exc
    missing = [k for k in ("space", "bones", "geometry", "max_influences") if k not in attrs]
    if missing:
        raise InputError(f"{what} is incomplete: attributes {missing} are missing")
    if attrs["space"] != SPACE:
        raise InputError(f"{what}: space is {attrs['space']!r}, expected {SPACE!r}")
    try:
        indices = np.asarray(group["indices"][...])
        weights = np.asarray(group["weights"][...])
    except Exception as exc:
        raise InputError(f"{what} is incomplete or damaged: {exc}") from exc
    vw = VoxelWeights(indices=indices, weights=weights, bones=[str(b) for b in attrs["bones"]],
                      geometry=dict(attrs["geometry"]), method=str(attrs.get("method", "")),
                      sharpness=float(attrs.get("sharpness", 1.0)))
    _check_weights(vw, what)
    if int(attrs["max_influences"]) != vw.max_influences:
        raise InputError(f"{what}: max_influences {attrs['max_influences']} but arrays have "
                         f"{vw.max_influences} slots")
    if weights.size:
        lo, hi = float(weights.min()), float(weights.max())
        if not (lo >= 0.0 and hi <= 1.0 + 1e-6):  # also catches NaN
            raise InputError(f"{what}: weights outside [0, 1] (range {lo:.3g}..{hi:.3g})")
        err = float(np.max(np.abs(weights.sum(axis=-1, dtype=np.float64) - 1.0)))
        if not err <= 1e-3:
            raise InputError(f"{what}: weights do not sum to 1 (off by up to {err:.3g}); incomplete store?")
    return vw


def _check_weights(vw: VoxelWeights, what: str) -> None:
    idx, w = np.asarray(vw.indices), np.asarray(vw.weights)
    if idx.ndim != 4 or w.shape != idx.shape:
        raise InputError(f"{what}: indices {idx.shape} and weights {w.shape} must share a (Z, Y, X, K) shape")
    if idx.dtype != np.uint8 or w.dtype != np.float32:
        raise InputError(f"{what}: indices must be uint8 and weights float32, got {idx.dtype}, {w.dtype}")
    if not vw.bones:
        raise InputError(f"{what}: no bones")
    size = vw.geometry.get("size") if isinstance(vw.geometry, dict) else None
    if size is None or tuple(int(s) for s in size)[::-1] != idx.shape[:3]:
        raise InputError(f"{what}: geometry size {size} does not match the array shape {idx.shape[:3]}")
    if idx.size and int(idx.max()) >= len(vw.bones):
        raise InputError(f"{what}: bone index {int(idx.max())} out of range for {len(vw.bones)} bones")
