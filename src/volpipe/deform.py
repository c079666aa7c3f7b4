"""Volume skeletal-subspace deformation (SSD) by backward mapping (Rhee et al. 2007, section 5).

Every rest (base-pose) point ``x`` carries skinning weights ``w_j(x)`` of bone transforms ``T_j``
(4x4, base -> pose, LPS mm).  Its posed position is ``M(x) x`` with the blended transform

* ``blend="linear"`` (the paper): ``M(x) = sum_j w_j(x) T_j``;
* ``blend="dq"``: the rigid transform of the normalised dual quaternion ``sum_j w_j(x) q_j``.

The weights at ``x`` are trilinear interpolations of the per-voxel (bone, weight) pairs of the
weight store (``weight_interpolation="nearest"`` picks the nearest voxel's).  Bone voxels carry
one-hot weights, so bone moves exactly rigidly; soft tissue follows the blended transform.

Backward mapping: every output voxel ``y`` (a physical point of the output grid) gets the rest
point ``x`` with ``M(x) x = y``, its pre-image.  Two methods find them.

``method="scan"`` (the default in memory; :mod:`volpipe.scan_conversion`) scan-converts the
forward-mapped rest grid: the weight grid's cells of ``coarse`` voxels are cut into Kuhn
tetrahedra whose corners are mapped forward exactly, every output voxel inside a posed
tetrahedron takes the pre-image of the tetrahedron's affine map, and where the blend bends over
a cell (measured at its centre and face centres) that pre-image starts the chord iteration
``x <- x + A (y - M(x) x)`` (``A`` the tetrahedron's inverse) down to ``tolerance``; cells whose
blend bends further than ``max_residual`` are cut in two along each axis first; a cell whose
blend is so nearly affine that one affine map of its corners stays within its error budget is
scanned whole by that map instead of tetrahedron by tetrahedron.  Bone priority
and body priority decide between the pre-images of a fold, as below.  A cell wholly in the air
(with a body mask) whose blend bends by more than ``0.8 * max_residual`` gives no pre-images.

``method="fixed-point"`` solves ``M(x) x = y`` by
the skinning-aware fixed point ``x <- M(x)^-1 y``.  Solving every voxel is the expensive part,
so the output grid is covered by coarse cells of ``coarse`` voxels:

1. **Nodes.**  The cells' corners are solved first, each started from the previous node's
   pre-image along its row (row segments of ``segment`` voxels, aligned to the chunk grid, so that
   the chunked path reproduces the in-memory path exactly), then, if that start does not reach
   ``tolerance``, from every candidate bone's ``T_j^-1 y``: a bone whose influence region (the
   chunk-level bounding box of its non-zero weights) contains that start; bones that carry
   weight at the nearest voxel of their start are tried first, the others only if the first ones
   find no pre-image.  The candidate with the smallest residual ``|M(x) x - y|`` is kept.
2. **Cells.**  A cell whose 8 nodes have pre-images and whose interpolated pre-images at its
   centre and face centres have residuals below ``3 * tolerance`` is *interpolated*: its voxels'
   pre-images are the trilinear interpolation of its nodes' (exact where the cell moves rigidly).
   Its other voxels are solved one by one: from the interpolated start (then the bones' starts)
   when all its nodes have pre-images, from the nearest valid node's pre-image in a cell where
   only some have, and not at all in a cell where none has.
3. **Bone priority.**  Where the blended mapping folds (a finger flexed against the palm) an
   output voxel can have several pre-images; bone is solid, so an output voxel covered by a posed
   bone ``b`` whose rigid pre-image ``T_b^-1 y`` lies nearest a voxel of ``b`` (one-hot weights)
   takes that pre-image: every bone voxel moves rigidly out to its faces, as the piecewise-rigid
   baseline moves it, not only between bone voxel centres (where the blend is exactly ``T_b``).
   One whose rigid pre-image lies in a cell with some corners in ``b`` but nearest a voxel that
   is not is solved from ``T_b^-1 y`` first, and takes that pre-image when the fixed point
   converges there.

4. **Newton.**  Where the tissue is stretched to more than twice its length (the fixed point
   multiplies its error by ``-d dw/dx`` along a weight ramp whose bones move apart by ``d``, and
   diverges there) no start converges, though a pre-image exists.  A node or voxel whose best
   start left a residual up to 8 voxels, at a point in the rest grid and in the body (with a
   body mask), is then solved by damped Newton on ``M(x) x - y`` from that point (Jacobian by
   finite differences, steps halved until the residual falls), with trilinear weights.

The rest volume is then sampled trilinearly at ``x`` (through the rest image's own origin, spacing
and direction).  Output voxels whose best residual exceeds ``max_residual`` voxels, or whose
pre-image lies outside the rest grid, get no pre-image: they are 0 in ``valid`` and hold
``default`` in the image.

The kernels are numba, in :mod:`volpipe.preimage` (the fixed point's) and
:mod:`volpipe.scan_conversion` (``parallel=True`` in memory; one block per dask task, without the
GIL, in the chunked path, where :func:`deform_chunked` maps :func:`_deform_block` over the output
chunks, each block reading only the tiles of the zarr stores that can hold its pre-images, through
a pool of decoded tiles that the process's blocks share).  Both methods run in both paths: the
scan conversion of a block converts the cells whose forward images can reach it, known from a
first pass over the weight tiles (:func:`_survey_weights`, which for the fixed point finds where
each bone has weight instead; :func:`_scan_reach`, :func:`_scan_region`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import mmap
import os
import sys
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numba
import numpy as np
import SimpleITK as sitk

from volpipe.io import SPACE, InputError, atomic_path, image_geometry, write_image
from volpipe.preimage import (
    _MISS,
    _VALID,
    _grow_one_hot_boxes,
    _matrix_field,
    _one_hot_map,
    _presence,
    _run_parallel,
    _run_serial,
)
from volpipe.scan_conversion import (
    _AIR,
    _FINE,
    _LINEAR,
    _POLISH,
    _SKIP,
    _cells,
    _cells_serial,
    _fine_nodes,
    _fine_nodes_serial,
    _lattice,
    _lattice_serial,
    _scan,
    _scan_serial,
)
from volpipe.scan_conversion import _residuals as _scan_residuals
from volpipe.spatial import index_to_physical_matrix

if TYPE_CHECKING:  # pragma: no cover
    from volpipe.weights import VoxelWeights

__all__ = [
    "BLENDS",
    "METHODS",
    "Deformed",
    "deform_volume",
    "deform_chunked",
    "deform_labels",
    "piecewise_rigid",
    "piecewise_rigid_labels",
    "write_volume_zarr",
    "read_volume_zarr",
    "chunk_edges",
    "LABEL_INTERPOLATIONS",
    "BONE_LABEL_INTERPOLATION",
    "signed_distance_mm",
]

BLENDS = ("linear", "dq")
METHODS = ("scan", "fixed-point")
_WEIGHT_INTERPOLATIONS = ("linear", "nearest")
LABEL_INTERPOLATIONS = ("linear", "distance", "nearest")
# how the workflow moves bone label maps (compact shapes, two voxels across or more, where the
# signed distance follows the moved shape more closely than the vote; the vote, the default,
# keeps structures one voxel thin better)
BONE_LABEL_INTERPOLATION = "distance"
_MAX_BONES = 254
_PARALLEL_CHUNK = 8  # rows per dynamically scheduled parallel chunk
_MAX_GROW = 16  # largest growth of a chunked block's margin (pad * _MAX_GROW voxels)
_MAX_PASSES = 8  # passes of a chunked block that read the tiles its misses asked for
# bytes of decoded tiles that the chunked blocks of one process share (_TilePool; a 64-voxel tile
# with 4 weights, the rest image and a body mask is 6.5 MiB)
_TILE_POOL_BYTES = 1024 * 2**20
# the chunked engine's output chunks (its dask blocks) by default, per method: the scan converts
# the ring of cells around a block again in each block, a smaller share of a larger block
# (1024 x 1024 x 512: 197 s and a 1.78 GB peak at 128 against 264 s and 1.68 GB at 64); the
# fixed point's chunks are also its warm-start segments, the memory engine's at 64
_DEFAULT_CHUNKS = {"scan": 128, "fixed-point": 64}
# edge (voxels, at most) of the scan's weight tiles, whatever the chunks: the pool (1 GiB) holds
# 157 tiles of 64 (6.5 MiB each) but only 19 of 128, too few for blocks of 128 within 2 GB
_SCAN_TILE = 64
# mmap's MAP_NORESERVE (Python exposes it from 3.13 on; Linux's value before that)
_MAP_NORESERVE = getattr(mmap, "MAP_NORESERVE", 0x4000 if sys.platform.startswith("linux") else 0)
# the piecewise-rigid baseline (piecewise_rigid and piecewise_rigid_labels): rest voxels (of the hard
# assignment's grid) this far beyond a bone's own are where its candidate pre-images are tried
_RIGID_REACH = 4
# output voxels per slab of the baseline's candidates (bounds their arrays, about 100 bytes a voxel)
_RIGID_SLAB_VOXELS = 1 << 20
# the scan conversion's cell plans (volpipe.scan_conversion): a cell whose affine error is below
# _SCAN_LINEAR times the tolerance is kept linear; one wholly in the air is kept linear below
# _SCAN_AIR_KEPT times max_residual, polished up to _SCAN_AIR times max_residual and gives no
# pre-image above
_SCAN_LINEAR, _SCAN_AIR_KEPT, _SCAN_AIR = 3.0, 0.5, 0.8
_SCAN_AFFINE = 0.5  # of the error a linear cell may still take, what one affine map of it may add
_SCAN_SPLIT = 2  # a fine cell is cut into this many sub-cells along each axis
# the scan conversion's kernels, serial (one chunked block per dask task) and parallel (in memory)
_SCAN_KERNELS = {False: (_lattice_serial, _cells_serial, _fine_nodes_serial, _scan_serial),
                 True: (_lattice, _cells, _fine_nodes, _scan)}


@dataclass(frozen=True)
class Deformed:
    """Result of a volume deformation.

    Attributes
    ----------
    image : SimpleITK.Image
        Deformed volume on the output grid (float32, or the label type for label maps).
    valid : SimpleITK.Image
        uint8 on the same grid: 1 where a pre-image was found, 0 where none was.
    residual_vox : ndarray of shape (Z, Y, X) or None
        ``|M(x) x - y|`` of the chosen pre-image in output-voxel units (NaN where no candidate
        was tried), when asked for.
    labels : SimpleITK.Image or None
        A label map on the rest grid moved through the same pre-images (0 where none was found),
        when one was given.
    """

    image: sitk.Image
    valid: sitk.Image
    residual_vox: np.ndarray | None = None
    labels: sitk.Image | None = None


# ============================================================================ public API
def deform_volume(
    rest: sitk.Image,
    weights: VoxelWeights,
    transforms: Mapping[str, np.ndarray],
    *,
    reference: sitk.Image | None = None,
    blend: str = "linear",
    iterations: int = 12,
    tolerance: float = 0.05,
    max_residual: float = 0.5,
    default: float = 0.0,
    weight_interpolation: str = "linear",
    segment: int = 64,
    coarse: int = 4,
    return_residual: bool = False,
    bone_priority: bool = True,
    body: sitk.Image | None = None,
    method: str = "scan",
    labels: sitk.Image | None = None,
    label_interpolation: str = "linear",
) -> Deformed:
    """Deform a rest volume with per-bone transforms (in memory, numba-parallel).

    Parameters
    ----------
    rest : SimpleITK.Image
        Base-pose volume (any scalar type; sampled as float32).
    weights : VoxelWeights
        Per-voxel (bone, weight) pairs, ``indices``/``weights`` of shape (Z, Y, X, K) on the grid
        ``weights.geometry`` (usually the rest grid).
    transforms : mapping of str to ndarray of shape (4, 4)
        Base -> pose matrix of every bone in ``weights.bones``.
    reference : SimpleITK.Image, optional
        Output grid (size, spacing, origin, direction); the rest grid by default.
    blend : {"linear", "dq"}
        Linear blending of matrices (the paper) or dual-quaternion blending.
    iterations : int
        Fixed-point iterations per start.
    tolerance : float
        Residual (output voxels) under which a start is accepted at once.
    max_residual : float
        Residual (output voxels) above which the voxel has no pre-image.
    default : float
        Value of output voxels without a pre-image.
    weight_interpolation : {"linear", "nearest"}
        How the weights at a rest point are read from the store.
    segment : int
        Row segment length of the warm start (the chunk edge of :func:`deform_chunked`; the two
        paths agree voxel for voxel when both use the same value).
    coarse : int
        Edge (output voxels) of the coarse cells whose corner nodes are solved first (see the
        module notes): the pre-images inside a cell are interpolated from its 8 nodes when
        that is accurate to ``3 * tolerance``, solved voxel by voxel otherwise.  A cell none of
        whose nodes has a pre-image is left without: a valid island smaller than a cell, wholly
        inside a region without pre-images, is lost.  0 or 1 solves every voxel.
    return_residual : bool
        Whether to return the per-voxel residual (evaluated at every voxel, also in
        interpolated cells).
    bone_priority : bool
        Where the blended mapping folds and an output voxel has several pre-images, the one in a
        posed bone wins (bone is solid; see :func:`_rigid_boxes`).  :func:`deform_chunked`
        does the same.
    body : SimpleITK.Image, optional
        Body mask of the rest volume (non-zero inside the skin; on the rest grid).  Where the
        mapping folds, a pre-image in the body wins over one in the air around it (a fingertip
        pressed into the palm stays tissue instead of taking the air that was there in the base
        pose); output voxels whose pre-image is not in the body are tried from every bone.
    method : {"scan", "fixed-point"}
        How the pre-images are found (see the module notes): ``"scan"`` scan-converts the
        forward-mapped rest grid's cells of ``coarse`` weight voxels, polishing the pre-images
        by the chord iteration where the blend is not affine over a cell (``segment`` plays no
        part); ``"fixed-point"`` solves the output grid's coarse nodes and cells by the fixed
        point, as :func:`deform_chunked` does (the two agree voxel for voxel).  ``"scan"``
        needs ``weight_interpolation="linear"`` (the nearest voxel's weights make the forward
        map tear at every voxel face).
    labels : SimpleITK.Image, optional
        A label map on the rest grid to move with the volume, as :func:`deform_labels` moves it
        with the same options (the same label map, voxel for voxel): the scan conversion reuses
        the volume's pre-images, so that the labels cost no second pass.
    label_interpolation : {"linear", "distance", "nearest"}
        How ``labels`` are resampled (:func:`deform_labels`' ``interpolation``).

    Returns
    -------
    Deformed
        Image (float32) and valid mask on the output grid (and the moved ``labels``).

    Raises
    ------
    InputError
        If a bone lacks a transform, a transform is not a finite 4x4 matrix, ``labels`` is not an
        integer map on the rest grid, or an option is bad.
    """
    out = reference if reference is not None else rest
    label_arr = _check_labels_on(labels, rest, label_interpolation)
    rest_arr = sitk.GetArrayViewFromImage(rest).astype(np.float32, copy=False)
    body_arr = _body_array(body, rest)
    options = dict(blend=blend, iterations=iterations, tolerance=tolerance, max_residual=max_residual,
                   weight_interpolation=weight_interpolation, segment=segment, coarse=coarse,
                   bone_priority=bone_priority, body=body_arr, method=method)
    image, status, residual, pre = _deform_array(
        rest_arr, _grid_of(rest), weights, transforms, _grid_of(out), default=default, nearest_sample=False,
        want_residual=return_residual, want_pre=labels is not None, **options)
    moved_labels = None
    if labels is not None:
        move = _kernel_move(labels, weights, transforms, out, options, known=(status, pre))
        moved_labels = _move_labels(labels, label_arr, move, reference, label_interpolation)
    return Deformed(
        image=_image_like(image, out),
        valid=_image_like(status, out),
        residual_vox=residual if return_residual else None,
        labels=moved_labels,
    )


def deform_labels(
    labels: sitk.Image,
    weights: VoxelWeights,
    transforms: Mapping[str, np.ndarray],
    *,
    reference: sitk.Image | None = None,
    blend: str = "linear",
    iterations: int = 12,
    tolerance: float = 0.05,
    max_residual: float = 0.5,
    segment: int = 64,
    coarse: int = 4,
    bone_priority: bool = True,
    interpolation: str = "linear",
    body: sitk.Image | None = None,
    method: str = "scan",
) -> sitk.Image:
    """Move a label map through the same backward mapping.

    Parameters
    ----------
    labels : SimpleITK.Image
        Integer label map on the rest grid (values from 0 to below 2**24).
    weights, transforms, reference, blend, iterations, tolerance, max_residual, segment, coarse, bone_priority, body, method
        As :func:`deform_volume` (the same ``body`` and ``method`` give the same pre-images as the
        volume's).
    interpolation : {"linear", "distance", "nearest"}
        ``"linear"``: every output voxel takes the label with the largest trilinear weight
        among the 8 rest voxels around its pre-image (SimpleITK's label-linear; a label boundary
        moves by fractions of a voxel, as a smooth surface would); ``"distance"``: among those
        8 labels, the one whose signed distance (:func:`signed_distance_mm`, trilinear) is
        lowest there, or 0 where 0 is among them and no other label's is below 0, which follows
        a moved shape two voxels across or more more closely than the vote but keeps a layer
        one voxel thin less well (:data:`BONE_LABEL_INTERPOLATION`: how the workflow moves
        bones); ``"nearest"``: the nearest rest voxel's label.

    Returns
    -------
    SimpleITK.Image
        Label map of ``labels``' pixel type on the output grid; 0 where no pre-image was found.
    """
    arr = _check_labels(labels, interpolation)
    options = dict(blend=blend, iterations=iterations, tolerance=tolerance, max_residual=max_residual,
                   weight_interpolation="linear", segment=segment, coarse=coarse, bone_priority=bone_priority,
                   body=_body_array(body, labels), method=method)
    move = _kernel_move(labels, weights, transforms, reference if reference is not None else labels, options)
    return _move_labels(labels, arr, move, reference, interpolation)


_Move = Callable[[np.ndarray, bool, bool], tuple[np.ndarray | None, np.ndarray, np.ndarray | None]]


def _kernel_move(labels: sitk.Image, weights: VoxelWeights, transforms: Mapping[str, np.ndarray],
                 out: sitk.Image, options: Mapping[str, Any], *,
                 known: tuple[np.ndarray, np.ndarray | None] | None = None) -> _Move:
    """The ``move`` of :func:`_move_labels` by the SSD's kernels with ``options`` (those of
    :func:`_deform_array` that choose the pre-images): it deforms a rest array on the grid of
    ``labels`` onto ``out``'s grid.  ``known`` (status, pre-images) of a pass already made with the
    same options, where it holds the pre-images (the scan conversion's), is returned instead of
    any pass, with no image (None): the labels are then read at those pre-images."""

    def move(values: np.ndarray, nearest: bool, want_pre: bool) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        if known is not None and known[1] is not None:
            return None, known[0], known[1]  # the labels are read at the known pre-images
        image, status, _, pre = _deform_array(values, _grid_of(labels), weights, transforms, _grid_of(out),
                                              default=0.0, nearest_sample=nearest, want_residual=False,
                                              want_pre=want_pre, **options)
        return image, status, pre

    return move


def piecewise_rigid_labels(
    labels: sitk.Image,
    labels_or_weights: sitk.Image | VoxelWeights,
    transforms: Mapping[str, np.ndarray],
    *,
    reference: sitk.Image | None = None,
    bone_labels: Mapping[str, int] | None = None,
    interpolation: str = "linear",
    body: sitk.Image | None = None,
) -> sitk.Image:
    """Move a label map with the piecewise-rigid baseline (:func:`piecewise_rigid`).

    ``interpolation`` as :func:`deform_labels`, so that the baseline and the SSD are compared
    with the same label resampling; ``body`` as :func:`piecewise_rigid` (the same ``body`` gives
    the volume's pre-images).
    """
    arr = _check_labels(labels, interpolation)
    hard = _hard_assignment(labels_or_weights, bone_labels)
    pre, found = _rigid_preimages(hard, transforms, _grid_of(reference if reference is not None else labels),
                                  max_residual=0.5, body=_body_array(body, labels), body_grid=_grid_of(labels))
    return _move_labels(labels, arr, _rigid_move(labels, pre, found), reference, interpolation)


def _rigid_move(labels: sitk.Image, pre: np.ndarray, found: np.ndarray) -> _Move:
    """The ``move`` of :func:`_move_labels` by the baseline's pre-images ``pre`` where ``found``:
    a rest array on the grid of ``labels`` sampled there."""
    label_grid = _grid_of(labels)

    def move(values: np.ndarray, nearest: bool, want_pre: bool) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
        image, status = _sample_at(values, label_grid, pre, found, nearest=nearest, default=0.0)
        return image, status, pre

    return move


def _check_labels(labels: sitk.Image, interpolation: str) -> np.ndarray:
    if interpolation not in LABEL_INTERPOLATIONS:
        raise InputError(f"deform_labels: interpolation must be one of {list(LABEL_INTERPOLATIONS)}, "
                         f"got {interpolation!r}")
    arr = sitk.GetArrayViewFromImage(labels)
    if arr.dtype.kind == "f" or (arr.size and (int(np.max(arr)) >= 2**24 or int(np.min(arr)) < 0)):
        raise InputError("deform_labels: labels must be an integer image with values from 0 to below 2**24")
    return arr


def _check_labels_on(labels: sitk.Image | None, rest: sitk.Image, interpolation: str) -> np.ndarray | None:
    """The array of ``labels`` moved with ``rest`` (checked: an integer map on the rest grid), or
    None without labels."""
    if labels is None:
        return None
    _check_on_rest_grid(labels, rest, "the label map to move with the volume")
    return _check_labels(labels, interpolation)


def _body_array(body: sitk.Image | None, rest: sitk.Image) -> np.ndarray | None:
    """The body mask as a uint8 array on the rest grid (checked), or None."""
    if body is None:
        return None
    _check_on_rest_grid(body, rest, "the body mask")
    return np.ascontiguousarray(sitk.GetArrayViewFromImage(body) != 0, dtype=np.uint8)


def _check_on_rest_grid(image: sitk.Image, rest: sitk.Image, what: str) -> None:
    """Raise unless ``image`` (``what`` it is, for the message) lies on the rest grid: the same size
    and index-to-physical matrix (spacing, origin and direction) within 1e-4."""
    if tuple(image.GetSize()) != tuple(rest.GetSize()) or not np.allclose(
            index_to_physical_matrix(image), index_to_physical_matrix(rest), atol=1e-4):
        raise InputError(f"deform: {what} (size {image.GetSize()}) is not on the rest grid "
                         f"(size {rest.GetSize()}, same spacing, origin and direction needed)")


def _move_labels(labels: sitk.Image, arr: np.ndarray, move: Any, reference: sitk.Image | None,
                 interpolation: str) -> sitk.Image:
    """Labels on the output grid: nearest rest voxel, or a choice among the labels of the 8 rest
    voxels around each pre-image (their trilinear-weight vote, or the lowest signed distance:
    :func:`deform_labels`).

    ``move(values, nearest, want_pre)`` deforms a rest array: (image, status, pre-images).  The
    pre-images (physical, (Z, Y, X, 3)) come from the scan conversion, which keeps them in the
    one pass that it makes; the fixed point keeps none (None), and the pre-images are then read
    back by moving the rest index coordinates (three passes), which trilinear sampling
    reproduces exactly.  A ``move`` that holds the pre-images of an earlier pass returns them
    with no image (None): the labels are then read at them, nearest ones too."""
    out = reference if reference is not None else labels
    if interpolation == "nearest":
        image, status, pre = move(arr.astype(np.float32), True, False)
        if image is not None:
            return _image_like(image.astype(arr.dtype), out)
        moved = None
    else:
        index = [np.broadcast_to(np.arange(n, dtype=np.float32).reshape([-1 if a == k else 1 for a in range(3)]),
                                 arr.shape) for k, n in enumerate(arr.shape)]  # z, y, x: views, made whole when moved
        moved, status, pre = move(index[0], False, True)
    valid = status == _VALID
    if pre is not None:  # the rest grid's continuous index (x, y, z) of the physical pre-images
        to_index = _grid_of(labels).to_index
        u = np.ascontiguousarray((pre[valid] @ to_index[:3, :3].T + to_index[:3, 3]).T[::-1])  # (3, N) z, y, x
    else:
        coordinates = [moved, *(move(coordinate, False, False)[0] for coordinate in index[1:])]
        u = np.stack([c[valid] for c in coordinates]).astype(np.float64)  # (3, N) z, y, x
    shape = np.asarray(arr.shape)[:, None]
    if interpolation == "nearest":  # as the kernels' nearest sample: clamped, rounded half up
        result = np.zeros(valid.shape, arr.dtype)
        result[valid] = arr[tuple(np.floor(np.clip(u, 0.0, shape - 1.0) + 0.5).astype(np.int64))]
        return _image_like(result, out)
    u = np.clip(u, 0.0, shape - 1.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), np.maximum(shape - 2, 0))
    f = u - i0
    offsets = [np.array([(c >> 2) & 1, (c >> 1) & 1, c & 1])[:, None] for c in range(8)]  # z, y, x
    # flat indices of the 8 corners (an axis of one voxel has no second corner: its step is 0)
    steps = np.where(shape[:, 0] > 1, np.array([arr.shape[1] * arr.shape[2], arr.shape[2], 1]), 0)
    first = steps @ i0
    flat = np.ascontiguousarray(arr).reshape(-1)
    corner_labels = np.stack([flat[first + int(steps @ d[:, 0])] for d in offsets])
    voted = corner_labels[0].copy()
    mixed = np.flatnonzero((corner_labels != corner_labels[0]).any(axis=0))  # the vote is needed only there
    if mixed.size:
        fm, cm = f[:, mixed], corner_labels[:, mixed]
        corner_weights = np.stack([np.prod(np.where(d == 1, fm, 1.0 - fm), axis=0) for d in offsets])
        if interpolation == "distance":
            voted[mixed] = _distance_vote(arr, np.asarray(labels.GetSpacing(), np.float64)[::-1], i0[:, mixed],
                                          corner_weights, cm, offsets)
        else:
            score = np.stack([np.sum(corner_weights * (cm == cm[c]), axis=0) for c in range(8)])
            voted[mixed] = cm[np.argmax(score, axis=0), np.arange(mixed.size)]
    result = np.zeros(valid.shape, arr.dtype)
    result[valid] = voted
    return _image_like(result, out)


def signed_distance_mm(inside: np.ndarray, spacing: Any) -> np.ndarray:
    """Signed distance (mm) of every voxel of a mask to its boundary, taken through the middles
    between its voxels and the others: half of (distance to the nearest voxel of the mask minus
    distance to the nearest voxel outside it), negative inside.

    Two face neighbours across the boundary get minus and plus half their spacing, so that the
    zero of the trilinear interpolation lies half way between them, as a label's boundary does.

    Parameters
    ----------
    inside : ndarray of bool, shape (Z, Y, X)
        The mask.
    spacing : sequence of 3 floats
        Voxel spacing along z, y, x (mm).

    Returns
    -------
    ndarray of float32, shape (Z, Y, X)
    """
    import scipy.ndimage as ndi

    inside = np.asarray(inside, dtype=bool)
    if not inside.any() or inside.all():
        raise InputError("signed_distance_mm: the mask must have voxels both inside and outside")
    spacing = np.asarray(spacing, np.float64)
    to_inside = ndi.distance_transform_edt(~inside, sampling=spacing)
    to_outside = ndi.distance_transform_edt(inside, sampling=spacing)
    return (0.5 * (to_inside - to_outside)).astype(np.float32)


_DISTANCE_MARGIN = 2  # voxels around a label's box where its signed distance is computed


def _distance_vote(arr: np.ndarray, spacing: np.ndarray, i0: np.ndarray, corner_weights: np.ndarray,
                   corner_labels: np.ndarray, offsets: list[np.ndarray]) -> np.ndarray:
    """The label of each pre-image whose 8 rest voxels hold different labels: among them, the one
    of the lowest trilinear signed distance (:func:`signed_distance_mm`); 0 (where it is among
    them) where no other label's is below 0.

    ``i0`` (3, M): the first corner's rest index (z, y, x); ``corner_weights`` and
    ``corner_labels`` (8, M): the trilinear weights and labels of the corners ``offsets``
    (z, y, x). Each label's distance is computed in its bounding box with a margin of
    :data:`_DISTANCE_MARGIN` voxels, one label at a time (the memory of one box)."""
    import scipy.ndimage as ndi

    m = corner_labels.shape[1]
    best = np.full(m, np.inf)
    chosen = np.zeros(m, arr.dtype)
    present = np.unique(corner_labels)
    present = present[present != 0]
    boxes = ndi.find_objects(arr, max_label=int(present.max()))  # any integer type, no copy
    shape = np.asarray(arr.shape)
    for value in present:  # ascending: on a tie the lower label wins
        rows = np.flatnonzero((corner_labels == value).any(axis=0))
        box = boxes[int(value) - 1]
        lo = np.array([s.start for s in box]) - _DISTANCE_MARGIN
        hi = np.array([s.stop for s in box]) + _DISTANCE_MARGIN
        lo, hi = np.maximum(lo, 0), np.minimum(hi, shape)
        inside = arr[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] == value
        if inside.all():  # no other label in the box (which then spans the grid): deep inside
            distance = np.full(inside.shape, -float(np.sum(shape * spacing)), np.float32)
        else:
            distance = signed_distance_mm(inside, spacing)
        # every corner of a cube that holds the label lies within a voxel of it: in the box
        local = i0[:, rows] - lo[:, None]
        at = np.zeros(rows.size)
        for c, d in enumerate(offsets):
            corner = np.minimum(local + d, (hi - lo - 1)[:, None])
            at += corner_weights[c, rows] * distance[tuple(corner)]
        lower = at < best[rows]
        best[rows[lower]] = at[lower]
        chosen[rows[lower]] = value
    background = (corner_labels == 0).any(axis=0) & (best >= 0.0)
    chosen[background] = 0
    return chosen


def piecewise_rigid(
    rest: sitk.Image,
    labels_or_weights: sitk.Image | VoxelWeights,
    transforms: Mapping[str, np.ndarray],
    *,
    reference: sitk.Image | None = None,
    bone_labels: Mapping[str, int] | None = None,
    max_residual: float = 0.5,
    default: float = 0.0,
    nearest_sample: bool = False,
    body: sitk.Image | None = None,
    labels: sitk.Image | None = None,
    label_interpolation: str = "linear",
) -> Deformed:
    """Baseline without blending: every rest voxel follows its nearest bone rigidly.

    Parameters
    ----------
    rest : SimpleITK.Image
        Base-pose volume.
    labels_or_weights : SimpleITK.Image or VoxelWeights
        A bone label map on the rest grid (then ``bone_labels`` names the label of each bone;
        every voxel follows the bone nearest to it in physical mm), or skinning weights (every
        voxel follows its largest-weight bone).
    transforms : mapping of str to ndarray of shape (4, 4)
        Base -> pose matrix per bone.
    reference : SimpleITK.Image, optional
        Output grid; the rest grid by default.
    bone_labels : mapping of str to int, optional
        Label value per bone name; required with a label map.
    max_residual, default
        As :func:`deform_volume`.
    nearest_sample : bool
        Sample the rest volume at the nearest voxel (for label maps) instead of trilinearly.
    body : SimpleITK.Image, optional
        Body mask of the rest volume (non-zero inside the skin; on the rest grid), as
        :func:`deform_volume`'s: where two bones' soft tissue lands on the same output voxel,
        tissue wins over air.
    labels, label_interpolation
        A label map on the rest grid to move through the same pre-images, as
        :func:`piecewise_rigid_labels` moves it (which takes ``max_residual`` 0.5, the default).

    Returns
    -------
    Deformed
        Every output voxel y takes one of the candidate pre-images ``x = T_j^-1 y`` of the
        bones j.  Bone j's own material (h, the bone of the rest voxel nearest x, is j) comes
        first; where two bones' material lands on the same voxel (a fold), bone voxels (one-hot
        weights, or the voxels of the label map) win over soft tissue (bone is solid, as in the
        volume SSD's bone priority), tissue over air (with ``body``, as the SSD's body
        priority), and then the first bone, in the weights' or ``bone_labels``' order.
        Elsewhere the candidate of the smallest residual ``|T_h x - y|`` (output voxels) is
        taken if it is at most ``max_residual``; output voxels without one are invalid (the
        tears).  A bone's candidate is tried only where it falls within ``_RIGID_REACH`` rest
        voxels of the box of the bone's own voxels.  Vectorised numpy: no compiled kernel.
    """
    hard = _hard_assignment(labels_or_weights, bone_labels)
    out = reference if reference is not None else rest
    _check_max_residual(max_residual)
    label_arr = _check_labels_on(labels, rest, label_interpolation)
    rest_grid = _grid_of(rest)
    pre, found = _rigid_preimages(hard, transforms, _grid_of(out), max_residual=float(max_residual),
                                  body=_body_array(body, rest), body_grid=rest_grid)
    image, status = _sample_at(sitk.GetArrayViewFromImage(rest), rest_grid, pre, found,
                               nearest=bool(nearest_sample), default=float(default))
    moved_labels = None
    if labels is not None:
        moved_labels = _move_labels(labels, label_arr, _rigid_move(labels, pre, found), reference,
                                    label_interpolation)
    return Deformed(image=_image_like(image, out), valid=_image_like(status, out), labels=moved_labels)


def _rigid_preimages(hard: _HardAssignment, transforms: Mapping[str, np.ndarray], out_grid: _Grid, *,
                     max_residual: float, body: np.ndarray | None, body_grid: _Grid
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The piecewise-rigid baseline's physical pre-image of every output voxel ((Z, Y, X, 3)) and
    whether it has one ((Z, Y, X) bool): see :func:`piecewise_rigid` (``body``: the body mask on
    ``body_grid``, or None; it is read at the rest voxel nearest a candidate, through
    :func:`_body_on` when its grid is not the hard assignment's)."""
    mats = _bone_matrices(hard.bones, transforms, "the piecewise-rigid baseline")
    w_grid = _grid_from_geometry(hard.geometry)
    bone = hard.bone
    n_w = np.asarray(bone.shape[::-1], np.float64)  # x, y, z
    forward = [np.vstack([f, [0.0, 0.0, 0.0, 1.0]]) for f in mats.forward]
    # each rest voxel's rank as its own bone's candidate: 0 bone, 1 soft tissue in the body, 2 air
    kind = np.where(hard.solid, 0, 1).astype(np.int8)
    if body is not None:
        kind[(kind == 1) & ~_body_on(body, body_grid, w_grid)] = 2
    # the best candidate so far: its rank (the kind of its own bone's material, 3: another bone's
    # material, 4: none) and residual
    rank = np.full(out_grid.shape, 4, np.int8)
    best = np.full(out_grid.shape, np.inf)
    pre_w = np.zeros((*out_grid.shape, 3))  # weight continuous index (x, y, z) of the best candidate
    for j, reach in enumerate(_bone_reaches(bone, len(hard.bones), n_w)):
        if reach is None:
            continue
        lo, hi = reach
        box = _landing_box(lo, hi, (out_grid.to_index @ forward[j] @ w_grid.to_phys)[:3], out_grid.shape)
        if box is None:
            continue
        # output index (x, y, z, 1) -> weight index of bone j's candidate T_j^-1 y
        to_w = (w_grid.to_index @ np.vstack([mats.inverse[j], [0.0, 0.0, 0.0, 1.0]]) @ out_grid.to_phys)[:3]
        # weight index (x, y, z, 1) -> T_h x - T_j x in output voxels, per bone h
        drift = np.stack([out_grid.to_index[:3, :3] @ (f - forward[j])[:3] @ w_grid.to_phys for f in forward])
        (z0, y0, x0), (z1, y1, x1) = box
        planes = max(1, _RIGID_SLAB_VOXELS // ((y1 - y0) * (x1 - x0)))
        ys, xs = np.arange(y0, y1, dtype=np.float64), np.arange(x0, x1, dtype=np.float64)
        for za in range(z0, z1, planes):
            zb = min(z1, za + planes)
            zs = np.arange(za, zb, dtype=np.float64)
            u = [to_w[k, 0] * xs[None, None, :] + to_w[k, 1] * ys[None, :, None] + to_w[k, 2] * zs[:, None, None]
                 + to_w[k, 3] for k in range(3)]  # weight index x, y, z of the candidates
            tried = rank[za:zb, y0:y1, x0:x1] > 0  # an earlier bone's bone voxel stays
            for k in range(3):
                tried &= (u[k] >= lo[k]) & (u[k] <= hi[k])
            zi, yi, xi = np.nonzero(tried)
            if not len(zi):
                continue
            uc = np.stack([a[tried] for a in u], axis=-1)  # (M, 3)
            near = np.clip(np.floor(uc + 0.5), 0, n_w - 1).astype(np.int64)
            h = bone[near[:, 2], near[:, 1], near[:, 0]]
            own = kind[near[:, 2], near[:, 1], near[:, 0]]
            own[h != j] = 3
            res = np.zeros(len(h))
            other = np.flatnonzero(h != j)
            if len(other):
                d = drift[h[other]]
                gap = np.einsum("mij,mj->mi", d[..., :3], uc[other]) + d[..., 3]
                res[other] = np.sqrt(np.sum(gap * gap, axis=-1))
            zi, yi, xi = zi + za, yi + y0, xi + x0
            was = rank[zi, yi, xi]
            better = (own < was) | ((own == was) & (res < best[zi, yi, xi]))  # strictly: the first bone wins a tie
            zi, yi, xi = zi[better], yi[better], xi[better]
            rank[zi, yi, xi] = own[better]
            best[zi, yi, xi] = res[better]
            pre_w[zi, yi, xi] = uc[better]
    found = best <= max_residual
    return pre_w @ w_grid.to_phys[:3, :3].T + w_grid.to_phys[:3, 3], found


def _body_on(body: np.ndarray, body_grid: _Grid, grid: _Grid) -> np.ndarray:
    """The body mask (on ``body_grid``) at every voxel of ``grid``: its own voxels where the two
    grids are one, else the body voxel nearest each voxel's centre (outside the mask's grid by
    more than half a voxel: air)."""
    to_body = body_grid.to_index @ grid.to_phys
    if body.shape == grid.shape and np.allclose(to_body, np.eye(4), atol=1e-6):
        return body != 0
    zz, yy, xx = np.indices(grid.shape, dtype=np.float64)
    u = [to_body[k, 0] * xx + to_body[k, 1] * yy + to_body[k, 2] * zz + to_body[k, 3] for k in range(3)]
    n = body.shape[::-1]
    kept = np.logical_and.reduce([(u[k] >= -0.5) & (u[k] <= n[k] - 0.5) for k in range(3)])
    i = [np.clip(np.floor(u[k] + 0.5), 0, n[k] - 1).astype(np.int64) for k in range(3)]
    return kept & (body[i[2], i[1], i[0]] != 0)


def _bone_reaches(bone: np.ndarray, nbones: int, n_w: np.ndarray) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Per bone, the rest-index box (lo, hi: x, y, z, continuous) where its candidate pre-images
    are tried: the box of its own voxels (``bone``: each voxel's bone), :data:`_RIGID_REACH`
    voxels wider, within half a voxel of the grid (``n_w``: its size x, y, z); None for a bone
    without voxels.  One pass over the grid for all bones (``scipy.ndimage.find_objects``)."""
    import scipy.ndimage as ndi

    reaches: list[tuple[np.ndarray, np.ndarray] | None] = []
    for box in ndi.find_objects(bone + 1, max_label=nbones):
        if box is None:
            reaches.append(None)
            continue
        first = np.array([s.start for s in box[::-1]], np.float64)  # x, y, z
        last = np.array([s.stop - 1 for s in box[::-1]], np.float64)
        reaches.append((np.maximum(first - _RIGID_REACH - 0.5, -0.5), np.minimum(last + _RIGID_REACH + 0.5, n_w - 0.5)))
    return reaches


def _landing_box(lo: np.ndarray, hi: np.ndarray, to_out: np.ndarray, out_shape: tuple[int, int, int]
                 ) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
    """Output-index box ((z0, y0, x0), (z1, y1, x1), end exclusive) that holds where the rest-index
    box [lo, hi] (x, y, z) lands under ``to_out`` (rest index (x, y, z, 1) -> output index), or
    None when it lands outside the output grid."""
    first, last = _mapped_box(lo, hi, to_out)
    start = np.maximum(first, 0)[::-1]
    stop = np.minimum(last + 1, np.asarray(out_shape[::-1]))[::-1]
    if np.any(stop <= start):
        return None
    return tuple(int(v) for v in start), tuple(int(v) for v in stop)  # type: ignore[return-value]


def _sample_at(values: np.ndarray, grid: _Grid, pre: np.ndarray, found: np.ndarray, *, nearest: bool,
               default: float) -> tuple[np.ndarray, np.ndarray]:
    """``values`` (an array on ``grid``) at physical points ``pre`` ((Z, Y, X, 3)) where ``found``:
    trilinear (or the nearest voxel), as the kernels sample (within half a voxel of the grid,
    clamped to its outermost voxels); (image float32, status uint8), ``default`` and 0 elsewhere."""
    import scipy.ndimage as ndi

    u = (pre[found] @ grid.to_index[:3, :3].T + grid.to_index[:3, 3])[:, ::-1].T  # (3, N) z, y, x
    shape = np.asarray(values.shape, np.float64)[:, None]
    inside = np.all((u >= -0.5) & (u <= shape - 0.5), axis=0)
    u = np.clip(u[:, inside], 0.0, shape - 1.0)
    data = np.asarray(values, dtype=np.float32)
    if nearest:
        got = data[tuple(np.floor(u + 0.5).astype(np.int64))]
    else:
        got = ndi.map_coordinates(data, u, order=1, mode="nearest", prefilter=False, output=np.float32)
    where = np.flatnonzero(found)[inside]
    image = np.full(found.size, default, np.float32)
    image[where] = got
    status = np.zeros(found.size, np.uint8)
    status[where] = _VALID
    return image.reshape(found.shape), status.reshape(found.shape)


def _check_max_residual(max_residual: float) -> None:
    if (isinstance(max_residual, bool) or not isinstance(max_residual, (int, float)) or not max_residual > 0
            or not math.isfinite(max_residual)):
        raise InputError(f"piecewise_rigid: max_residual must be a positive number of output voxels, "
                         f"got {max_residual!r}")


def deform_chunked(
    rest_zarr: str | os.PathLike[str],
    weights_zarr: str | os.PathLike[str],
    transforms: Mapping[str, np.ndarray],
    out_zarr: str | os.PathLike[str],
    *,
    chunks: int | None = None,
    scheduler: Any = None,
    reference: Mapping[str, Any] | sitk.Image | None = None,
    blend: str = "linear",
    iterations: int = 12,
    tolerance: float = 0.05,
    max_residual: float = 0.5,
    default: float = 0.0,
    weight_interpolation: str = "linear",
    coarse: int = 4,
    bone_priority: bool = True,
    pad: int = 4,
    body: bool = True,
    nifti: str | os.PathLike[str] | None = None,
    method: str = "scan",
) -> Path:
    """Deform a zarr rest volume block by block over the output chunks, each block reading only
    the tiles of the stores that it needs (memory bounds: :func:`_deform_block`).

    Parameters
    ----------
    rest_zarr : path-like
        Rest volume store written by :func:`write_volume_zarr` (OME-Zarr 0.5 group with a
        ``geometry`` attribute); its label image ``labels/body``, when present, is the body mask
        of :func:`deform_volume`'s ``body``.
    weights_zarr : path-like
        ``weights.zarr`` store (:func:`volpipe.weights.write_weights`).
    transforms : mapping of str to ndarray of shape (4, 4)
        Base -> pose matrix per bone.
    out_zarr : path-like
        Destination OME-Zarr 0.5 store: image ``0`` (float32) and label image ``labels/valid``
        (uint8); written under a temporary name and renamed.
    chunks : int, optional
        Edge of the output chunks, which are also the dask tasks' blocks (and the fixed point's
        warm-start segments); by default 128 for ``method="scan"`` and 64 for the fixed point
        (:func:`chunk_edges`, which also gives the edge of the tiles that the blocks read the
        input stores in: stores chunked at that edge read fastest).
    scheduler : distributed.Client or str, optional
        A dask distributed client (or its address); the threaded scheduler by default, with
        dask's ``num_workers`` threads (by default one per core).  Each thread holds one block
        at a time beside the process's tile pool (1 GiB), so the memory grows with the threads,
        not with the volume (1024 x 1024 x 512 in blocks of 128: a 1.78 GB peak on 2 threads,
        1.93 GB on 4).
    reference : SimpleITK.Image or geometry dict, optional
        Output grid; the rest grid by default.
    blend, iterations, tolerance, max_residual, default, weight_interpolation, coarse, bone_priority, method
        As :func:`deform_volume` (``chunks`` must be a multiple of ``coarse``).  With the same
        options the two agree: ``method="scan"`` to float rounding (each block scan converts the
        cells of the weight grid that can reach it, :func:`_scan_region`), ``"fixed-point"`` voxel
        for voxel with ``segment=chunks``.
    pad : int
        Voxels added around each block's input region.
    body : bool
        Use the rest store's body mask (label image ``labels/body``) when it has one, as
        :func:`deform_volume` uses its ``body``; False deforms without it (no body priority).
    nifti : path-like, optional
        Also write the deformed image as NIfTI (reads the whole output into memory).

    Returns
    -------
    pathlib.Path
        ``out_zarr``.
    """
    import dask.array as da
    import zarr

    _check_method(method, weight_interpolation)
    chunks, tile = chunk_edges(method, chunks=chunks, coarse=coarse)
    _check_options(blend, weight_interpolation, iterations, tolerance, max_residual, chunks, coarse)
    rest_p, weights_p = Path(rest_zarr), Path(weights_zarr)
    rest_group = _open_group(rest_p, "rest volume store")
    weights_group = _open_group(weights_p, "weights store")
    rest_geom = _store_geometry(rest_group, rest_p, "rest volume store")
    w_geom = _store_geometry(weights_group, weights_p, "weights store")
    bones = [str(b) for b in weights_group.attrs.get("bones", [])]
    if not bones:
        raise InputError(f"weights store {weights_p} has no 'bones' attribute")
    for name in ("indices", "weights"):
        if name not in weights_group:
            raise InputError(f"weights store {weights_p} has no {name!r} array")
    if "0" not in rest_group:
        raise InputError(f"rest volume store {rest_p} has no image array '0'")
    if tuple(rest_group["0"].shape) != tuple(int(n) for n in rest_geom["size"][::-1]):
        raise InputError(f"rest volume store {rest_p}: array '0' of shape {rest_group['0'].shape} does not "
                         f"match the geometry size {rest_geom['size']} (x, y, z)")
    has_body = bool(body) and "labels/body/0" in rest_group
    if has_body and tuple(rest_group["labels/body/0"].shape) != tuple(rest_group["0"].shape):
        raise InputError(f"rest volume store {rest_p}: label image 'labels/body' of shape "
                         f"{rest_group['labels/body/0'].shape} does not match the image {rest_group['0'].shape}")
    if tuple(weights_group["indices"].shape[:3]) != tuple(int(n) for n in w_geom["size"][::-1]):
        raise InputError(f"weights store {weights_p}: arrays do not match the geometry size {w_geom['size']}")
    if isinstance(reference, sitk.Image):
        out_geom = image_geometry(reference)
    else:
        out_geom = dict(reference) if reference is not None else dict(rest_geom)
    mats = _bone_matrices(bones, transforms, f"weights store {weights_p}")
    out_grid = _grid_from_geometry(out_geom)
    w_grid = _grid_from_geometry(w_geom)
    scan = method == "scan" and min(w_grid.shape) >= 2  # a grid one voxel thin has no cells: fixed point
    if not scan:
        tile = chunks  # the fixed point's tiles are its segments
    run = uuid.uuid4().hex
    if isinstance(scheduler, str):
        from distributed import Client

        scheduler = Client(scheduler)
    # one pass over the weight tiles: for the fixed point, where each bone has weight and its one-hot
    # voxels; for the scan conversion, where each group of cells can map to
    survey = _WeightSurvey(run=run, weights_path=str(weights_p), nbones=len(bones), tile=tile,
                           reach=(w_geom, out_geom, mats, BLENDS.index(blend), int(coarse)) if scan else None)
    influence, reach = _survey_weights(survey, w_grid.shape, scheduler)

    out_shape = tuple(int(n) for n in out_geom["size"][::-1])
    params = dict(
        rest_path=str(rest_p), weights_path=str(weights_p), rest_geom=rest_geom, w_geom=w_geom,
        out_geom=out_geom, mats=mats, blend=BLENDS.index(blend),
        winterp=_WEIGHT_INTERPOLATIONS.index(weight_interpolation), iterations=int(iterations),
        tolerance=float(tolerance), max_residual=float(max_residual), default=float(default),
        segment=int(chunks), pad=int(pad), coarse=int(coarse), body=has_body, run=run,
        scan=scan, bone_priority=bool(bone_priority), tile=tile,
    )
    if influence is not None:  # the fixed point's tiles of a block and its bones' rigid candidates
        lo, hi, olo, ohi, presence = influence
        rigid_lo, rigid_hi = (_rigid_boxes(olo, ohi, mats, w_grid, out_grid) if bone_priority
                              else _empty_boxes(len(bones)))
        params.update(lo=lo, hi=hi, presence=presence, rigid_lo=rigid_lo, rigid_hi=rigid_hi)
    if reach is not None:
        params.update(zip(("group", "reach_lo", "reach_hi"), reach, strict=True))
    out_p = Path(out_zarr)
    with atomic_path(out_p, directory=True) as tmp:
        group = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        z_img = group.create_array("0", shape=out_shape, dtype=np.float32,
                                   chunks=(chunks,) * 3, fill_value=float(default))
        labels = group.create_group("labels")
        labels.create_group("valid").create_array(
            "0", shape=out_shape, dtype=np.uint8, chunks=(chunks,) * 3, fill_value=0)
        # each task deforms one output chunk and writes it to both arrays (whole chunks: no
        # lock), returning only its count of valid voxels, so that no block waits in memory; the
        # tasks list the chunks in Morton order (dask runs independent tasks in the order of their
        # keys), so that the blocks that run close in time read nearly the same tiles and the
        # tile pool serves them (in row order, a block's neighbour in the next row of chunks
        # comes a whole row later, after the tiles they share have left the pool)
        try:
            order = _chunk_order(out_shape, chunks)
            chunk_index = da.from_array(order, chunks=(1, 3))
            counts = da.map_blocks(partial(_deform_and_store, params=params, out_path=str(tmp), chunks=chunks),
                                   chunk_index, drop_axis=1, chunks=((1,) * len(order),), dtype=np.int64,
                                   meta=np.empty((0,), np.int64))
            _compute([counts], scheduler)
        finally:
            _TILES.forget(params["run"])
            _OPENED.forget(params["run"])
        _write_ome_attrs(group, out_geom, name="deformed")
        _write_ome_attrs(labels["valid"], out_geom, name="valid", label=True)
        labels.attrs["ome"] = {"version": "0.5", "labels": ["valid"]}
        if nifti is not None:
            write_image(_image_from_geometry(np.asarray(z_img[...]), out_geom), nifti)
    return out_p


def chunk_edges(method: str = "scan", *, chunks: int | None = None, coarse: int = 4) -> tuple[int, int]:
    """The edges (voxels) of :func:`deform_chunked`'s output chunks and of the tiles in which its
    blocks read the input stores, for ``method`` and the given ``chunks`` (None: the method's
    default, 128 for the scan conversion, 64 for the fixed point).

    The scan's tiles are at most 64 voxels, a multiple of ``coarse`` (its cells must not straddle
    them), whatever the chunks; the fixed point's are its chunks.  Input stores (the rest volume
    of :func:`write_volume_zarr`, ``weights.zarr``) chunked at the tile edge are read without
    decoding more than each tile.

    Raises
    ------
    InputError
        For an unknown method, or chunks that are not a positive multiple of ``coarse``.
    """
    _check_method(method)
    if chunks is None:
        chunks = _DEFAULT_CHUNKS[method]
    _check_steps(chunks, coarse)
    if method != "scan":
        return chunks, chunks
    step = max(coarse, 1)
    return chunks, max(min(chunks, _SCAN_TILE) // step * step, step)


def _compute(collections: list[Any], client: Any) -> list[Any]:
    """The results of dask ``collections`` on dask's threaded scheduler, or on a distributed
    ``client``."""
    import dask

    if client is None:
        return list(dask.compute(*collections, scheduler="threads"))
    return list(client.compute(collections, sync=True))


def write_volume_zarr(
    image: sitk.Image, path: str | os.PathLike[str], *, chunks: int = 64, name: str = "image",
    body: sitk.Image | None = None,
) -> Path:
    """Write a 3-D image as an OME-Zarr 0.5 store (zarr v3), atomically.

    The array is ``0`` (shape (Z, Y, X), chunks ``chunks``\\ :sup:`3`); the ``multiscales``
    metadata carries the per-axis spacing (``scale``) and the origin (``translation``) for viewers
    such as napari, and the ``geometry`` attribute the full SimpleITK geometry (size, spacing,
    origin, direction), which is what volpipe reads back (OME-Zarr has no direction matrix).
    A ``body`` mask (on the image's grid) goes to the label image ``labels/body``, which
    :func:`deform_chunked` then uses as :func:`deform_volume` uses its ``body``.
    """
    import zarr

    arr = sitk.GetArrayViewFromImage(image)
    geom = image_geometry(image)
    mask = _body_array(body, image)
    block = tuple(min(chunks, n) for n in arr.shape)
    with atomic_path(path, directory=True) as tmp:
        group = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        z = group.create_array("0", shape=arr.shape, dtype=arr.dtype, chunks=block, fill_value=0)
        z[...] = arr
        _write_ome_attrs(group, geom, name=name)
        if mask is not None:
            labels = group.create_group("labels")
            body_group = labels.create_group("body")
            body_group.create_array("0", shape=arr.shape, dtype=np.uint8, chunks=block, fill_value=0)[...] = mask
            _write_ome_attrs(body_group, geom, name="body", label=True)
            labels.attrs["ome"] = {"version": "0.5", "labels": ["body"]}
    return Path(path)


def read_volume_zarr(path: str | os.PathLike[str], *, array: str = "0") -> sitk.Image:
    """Read an image store written by :func:`write_volume_zarr` or :func:`deform_chunked`.

    ``array="labels/valid/0"`` reads the valid mask of a :func:`deform_chunked` output.
    """
    p = Path(path)
    group = _open_group(p, "volume store")
    geom = _store_geometry(group, p, "volume store")
    if array not in group:
        raise InputError(f"volume store {p} has no array {array!r}")
    return _image_from_geometry(np.asarray(group[array][...]), geom)


# ============================================================================ preparation
@dataclass(frozen=True)
class _Grid:
    """A grid's shape (Z, Y, X), index->physical 4x4 and physical->index 4x4."""

    shape: tuple[int, int, int]
    to_phys: np.ndarray
    to_index: np.ndarray


def _grid_of(image: sitk.Image) -> _Grid:
    m = index_to_physical_matrix(image)
    return _Grid(tuple(int(n) for n in image.GetSize()[::-1]), m, np.linalg.inv(m))


def _grid_from_geometry(geom: Mapping[str, Any]) -> _Grid:
    d = np.asarray(geom["direction"], dtype=float).reshape(3, 3)
    s = np.asarray(geom["spacing"], dtype=float)
    m = np.eye(4)
    m[:3, :3] = d * s[None, :]
    m[:3, 3] = np.asarray(geom["origin"], dtype=float)
    return _Grid(tuple(int(n) for n in geom["size"][::-1]), m, np.linalg.inv(m))


@dataclass(frozen=True)
class _BoneMatrices:
    forward: np.ndarray  # (J, 3, 4) float64
    inverse: np.ndarray  # (J, 3, 4) float64
    dual_quat: np.ndarray  # (J, 8) float64: real (w, x, y, z), dual (w, x, y, z)


def _bone_matrices(bones: list[str], transforms: Mapping[str, np.ndarray], what: str) -> _BoneMatrices:
    if len(bones) > _MAX_BONES:
        raise InputError(f"{what}: at most {_MAX_BONES} bones are supported, got {len(bones)}")
    missing = [b for b in bones if b not in transforms]
    if missing:
        raise InputError(f"transforms lack bone(s) {missing} of {what}")
    fwd = np.zeros((len(bones), 3, 4))
    inv = np.zeros((len(bones), 3, 4))
    dq = np.zeros((len(bones), 8))
    for j, b in enumerate(bones):
        t = np.asarray(transforms[b], dtype=float)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise InputError(f"transform of bone {b!r} must be a finite 4x4 matrix, got shape {t.shape}")
        r = t[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) <= 0:
            raise InputError(f"transform of bone {b!r} is not rigid (rotation part not orthonormal)")
        fwd[j] = t[:3]
        inv[j, :, :3] = r.T
        inv[j, :, 3] = -r.T @ t[:3, 3]
        dq[j] = _dual_quaternion(r, t[:3, 3])
    return _BoneMatrices(fwd, inv, dq)


class _Layout(NamedTuple):
    """Where the voxels of a region of a grid lie in the kernel's flat arrays: local voxel
    (z, y, x) of the region is element ``z[z] + y[y] + x[x]`` (times the channels, for arrays of
    several); ``offset`` is the region's first voxel in the full grid (zyx).

    Dense (:func:`_dense_layout`): the region's own C order.  Tiled (:func:`_tiled_layout`):
    tile-major, each tile of the chunked path's blocks contiguous, so that a block's resident
    memory is the tiles it reads, not their bounding box.
    """

    offset: np.ndarray
    z: np.ndarray
    y: np.ndarray
    x: np.ndarray


def _dense_layout(shape: tuple[int, ...], offset: Any = (0, 0, 0)) -> _Layout:
    """C order over a region of ``shape`` (zyx) starting at ``offset``."""
    nz, ny, nx = (int(n) for n in shape[:3])
    return _Layout(np.array(offset, np.int64), np.arange(nz, dtype=np.int64) * (ny * nx),
                   np.arange(ny, dtype=np.int64) * nx, np.arange(nx, dtype=np.int64))


def _tiled_layout(extent: tuple[int, int, int], tile: int, offset: Any) -> _Layout:
    """Tile-major order over a region of ``extent`` voxels (zyx) covered by whole tiles of
    ``tile`` voxels: tile (tz, ty, tx) of the region fills elements from
    ``((tz * TY + ty) * TX + tx) * tile**3``, C order inside."""
    nt = [-(-int(n) // tile) for n in extent]
    cube = tile ** 3

    def axis(n: int, tile_stride: int, inner_stride: int) -> np.ndarray:
        i = np.arange(n, dtype=np.int64)
        return (i // tile) * tile_stride + (i % tile) * inner_stride

    return _Layout(np.array(offset, np.int64), axis(extent[0], nt[1] * nt[2] * cube, tile * tile),
                   axis(extent[1], nt[2] * cube, tile), axis(extent[2], cube, 1))


def _dual_quaternion(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit dual quaternion (real part with w >= 0) of the rigid motion ``x -> r x + t``."""
    q = _quaternion(r)
    tw, tx, ty, tz = 0.0, t[0], t[1], t[2]
    w, x, y, z = q
    dual = 0.5 * np.array([
        tw * w - tx * x - ty * y - tz * z,
        tw * x + tx * w + ty * z - tz * y,
        tw * y - tx * z + ty * w + tz * x,
        tw * z + tx * y - ty * x + tz * w,
    ])
    return np.concatenate([q, dual])


def _quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _check_steps(segment: int, coarse: int) -> None:
    if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 0:
        raise InputError(f"deform: coarse must be a non-negative integer, got {coarse!r}")
    if isinstance(segment, bool) or not isinstance(segment, int) or segment < 1:
        raise InputError(f"deform: segment/chunks must be a positive integer, got {segment!r}")
    if coarse > 1 and segment % coarse:
        raise InputError(f"deform: the chunk/segment length {segment} must be a multiple of coarse={coarse}")


def _check_options(blend: str, weight_interpolation: str, iterations: int, tolerance: float,
                   max_residual: float, segment: int, coarse: int) -> None:
    _check_steps(segment, coarse)
    if blend not in BLENDS:
        raise InputError(f"deform: blend must be one of {list(BLENDS)}, got {blend!r}")
    if weight_interpolation not in _WEIGHT_INTERPOLATIONS:
        raise InputError(f"deform: weight_interpolation must be one of {list(_WEIGHT_INTERPOLATIONS)}, "
                         f"got {weight_interpolation!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise InputError(f"deform: iterations must be a positive integer, got {iterations!r}")
    if not (tolerance > 0 and max_residual >= tolerance):
        raise InputError(f"deform: need 0 < tolerance <= max_residual, got {tolerance!r}, {max_residual!r}")


def _check_method(method: str, weight_interpolation: str = "linear") -> None:
    if method not in METHODS:
        raise InputError(f"deform: method must be one of {list(METHODS)}, got {method!r}")
    if method == "scan" and weight_interpolation != "linear":
        raise InputError("deform: method 'scan' needs weight_interpolation 'linear' (nearest-voxel weights tear the "
                         "forward map at every voxel face); use method 'fixed-point'")


def _check_weight_arrays(weights: Any) -> tuple[np.ndarray, np.ndarray]:
    idx = np.asarray(weights.indices)
    w = np.asarray(weights.weights)
    if idx.ndim != 4 or w.shape != idx.shape:
        raise InputError(f"skinning weights: indices {idx.shape} and weights {w.shape} must share a "
                         "(Z, Y, X, K) shape")
    size = tuple(int(n) for n in weights.geometry["size"][::-1])
    if size != idx.shape[:3]:
        raise InputError(f"skinning weights: geometry size {size[::-1]} does not match arrays {idx.shape[:3]}")
    if idx.size and int(idx.max()) >= len(weights.bones):
        raise InputError(f"skinning weights: bone index {int(idx.max())} out of range for "
                         f"{len(weights.bones)} bones")
    return (np.ascontiguousarray(idx, dtype=np.uint8), np.ascontiguousarray(w, dtype=np.float32))


def _deform_array(
    rest_arr: np.ndarray,
    rest_grid: _Grid,
    weights: Any,
    transforms: Mapping[str, np.ndarray],
    out_grid: _Grid,
    *,
    blend: str,
    iterations: int,
    tolerance: float,
    max_residual: float,
    default: float,
    weight_interpolation: str,
    nearest_sample: bool,
    segment: int,
    coarse: int,
    want_residual: bool,
    bone_priority: bool = False,
    body: np.ndarray | None = None,
    method: str = "scan",
    want_pre: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """In-memory driver shared by the public functions: (image, status uint8, residual, pre-images).

    With ``want_pre`` the scan conversion also returns every output voxel's physical pre-image
    ((Z, Y, X, 3), meaningful where the status is valid); the fixed point gives None."""
    _check_options(blend, weight_interpolation, iterations, tolerance, max_residual, segment, coarse)
    _check_method(method, weight_interpolation)
    idx, w = _check_weight_arrays(weights)
    mats = _bone_matrices(list(weights.bones), transforms, "skinning weights")
    w_grid = _grid_from_geometry(weights.geometry)
    if method == "scan" and min(idx.shape[:3]) >= 2:  # a grid one voxel thin has no cells: fixed point
        return _scan_array(rest_arr, rest_grid, idx, w, mats, w_grid, out_grid, blend=blend, iterations=iterations,
                           tolerance=tolerance, max_residual=max_residual, default=default,
                           nearest_sample=nearest_sample, coarse=coarse, want_residual=want_residual,
                           bone_priority=bone_priority, body=body, want_pre=want_pre)
    onehot = _one_hot_map(idx, w)
    k = idx.shape[3]
    field = (_matrix_field(idx, w, mats.forward).reshape(-1, 12) if _needs_field(blend, weight_interpolation, coarse)
             else np.zeros((0, 12), np.float32))
    lo, hi, presence = _influence_boxes(idx, w, len(weights.bones), segment)
    nbones = len(weights.bones)
    if bone_priority:
        olo, ohi = _empty_boxes(nbones)
        _grow_one_hot_boxes(onehot, np.zeros(3, np.int64), olo, ohi)
        rigid_lo, rigid_hi = _rigid_boxes(olo, ohi, mats, w_grid, out_grid)
    else:
        rigid_lo, rigid_hi = _empty_boxes(nbones)
    out = np.empty(out_grid.shape, np.float32)
    status = np.empty(out_grid.shape, np.uint8)
    residual = np.empty(out_grid.shape, np.float32)
    zero3 = np.zeros(3, np.int64)
    rest_flat = _read_only(_rest_values(rest_arr))
    body_flat = np.zeros(0, np.uint8) if body is None else np.ascontiguousarray(body, dtype=np.uint8).reshape(-1)
    nodes_x, nodes_s, cells, koff = _coarse_arrays((0, 0, 0), out_grid.shape, out_grid.shape, coarse)
    # dynamic scheduling: the cost of a row differs a lot (bone, blended tissue, no pre-image)
    previous_chunksize = numba.set_parallel_chunksize(_PARALLEL_CHUNK)
    try:
        _run_parallel(
            out, status, residual, zero3, np.asarray(out_grid.shape, np.int64), out_grid.to_phys[:3],
            np.ascontiguousarray(out_grid.to_index[:3, :3]), rest_flat, body_flat,
            _dense_layout(rest_arr.shape), np.asarray(rest_grid.shape, np.int64), rest_grid.to_index[:3].copy(),
            idx.reshape(-1, k), w.reshape(-1, k), onehot.reshape(-1), np.zeros(0, np.uint8), field,
            _dense_layout(idx.shape), np.asarray(w_grid.shape, np.int64), w_grid.to_index[:3].copy(),
            mats.forward, mats.inverse, mats.dual_quat, lo, hi, presence, int(segment), rigid_lo, rigid_hi,
            BLENDS.index(blend), _WEIGHT_INTERPOLATIONS.index(weight_interpolation),
            bool(nearest_sample), int(iterations), float(tolerance), float(max_residual),
            float(default), int(segment), int(max(coarse, 1)), nodes_x, nodes_s, cells, koff,
            bool(want_residual),
        )
    finally:
        numba.set_parallel_chunksize(previous_chunksize)
    return out, status, residual, None


def _rest_values(rest_arr: np.ndarray) -> np.ndarray:
    """The rest image's values for the in-memory kernels: float32, flat, C order."""
    return np.ascontiguousarray(rest_arr, dtype=np.float32).reshape(-1)


def _read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array``, as every call of a kernel (:func:`_scan_box`,
    :func:`_deform_array`, :func:`_deform_tiles`) passes the rest image: numba types a writable
    array (a copy, the tile pool) and a read-only one (a view of a SimpleITK image) apart, and
    would compile the kernel, and every function that it calls, once for each (30 to 40 s a
    kernel)."""
    view = array.view()
    view.flags.writeable = False
    return view


def _scan_array(
    rest_arr: np.ndarray,
    rest_grid: _Grid,
    idx: np.ndarray,
    w: np.ndarray,
    mats: _BoneMatrices,
    w_grid: _Grid,
    out_grid: _Grid,
    *,
    blend: str,
    iterations: int,
    tolerance: float,
    max_residual: float,
    default: float,
    nearest_sample: bool,
    coarse: int,
    want_residual: bool,
    bone_priority: bool,
    body: np.ndarray | None,
    want_pre: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``method="scan"`` of :func:`_deform_array` (:mod:`volpipe.scan_conversion`)."""
    step = max(int(coarse), 1)
    k = idx.shape[3]
    weights = _ScanWeights(w_grid, _dense_layout(idx.shape), idx.reshape(-1, k), w.reshape(-1, k))
    same_grid = rest_arr.shape[:3] == idx.shape[:3] and np.allclose(rest_grid.to_phys, w_grid.to_phys, atol=1e-9)
    rest = _ScanRest(rest_grid, _dense_layout(rest_arr.shape), _rest_values(rest_arr),
                     np.zeros(0, np.uint8) if body is None else np.ascontiguousarray(body, dtype=np.uint8).reshape(-1),
                     bool(same_grid), True)
    active = np.ones(_scan_cell_counts(w_grid.shape, step), np.uint8)
    out, status, pre = _scan_box(weights, rest, mats, out_grid, np.zeros(3, np.int64), active, None,
                                 out_start=np.zeros(3, np.int64), out_shape=out_grid.shape, parallel=True,
                                 blend=blend, iterations=iterations, tolerance=tolerance, max_residual=max_residual,
                                 default=default, nearest_sample=nearest_sample, step=step,
                                 keep_pre=want_residual or want_pre, bone_priority=bone_priority)
    if want_residual:
        wfull = np.asarray(w_grid.shape, np.int64)
        residual = _scan_residuals(status, pre, out_grid.to_phys[:3].copy(), np.ascontiguousarray(out_grid.to_index[:3, :3]),
                                   w_grid.to_index[:3].copy(), wfull, weights.layout, weights.idx, weights.w,
                                   mats.forward, mats.dual_quat, BLENDS.index(blend))
    else:
        residual = np.full(out_grid.shape, np.nan, np.float32)
    return out, status, residual, pre if want_pre else None


class _ScanWeights(NamedTuple):
    """The weights that a scan conversion reads: their grid, the layout of the flat arrays (of the
    whole grid: global voxel indices) and the flat (N, k) bone indices and weights."""

    grid: _Grid
    layout: _Layout
    idx: np.ndarray
    w: np.ndarray


class _ScanRest(NamedTuple):
    """The rest image that a scan conversion samples: the region of ``layout`` of its ``grid`` held
    in ``image`` (flat), with the body mask there (flat; empty without one), whether that grid is
    the weights' (a cell's body voxels are then counted directly: the region must hold the voxels
    of every active cell) and whether the layout is a box in C order (:func:`_dense_layout`, read
    with products rather than table look-ups)."""

    grid: _Grid
    layout: _Layout
    image: np.ndarray
    body: np.ndarray
    same_grid: bool
    dense: bool


def _scan_cell_counts(shape: tuple[int, ...], step: int) -> tuple[int, int, int]:
    """Coarse cells of the scan conversion along z, y, x of a weight grid of ``shape``: cell k spans
    voxels [k * step, min(k * step + step, n - 1)]."""
    return tuple(max((int(n) - 2) // step + 1, 0) for n in shape[:3])  # type: ignore[return-value]


def _scan_box(weights: _ScanWeights, rest: _ScanRest, mats: _BoneMatrices, out_grid: _Grid, c0: np.ndarray,
              active: np.ndarray, scanned: np.ndarray | None, *, out_start: np.ndarray, out_shape: tuple[int, ...],
              parallel: bool, blend: str, iterations: int, tolerance: float, max_residual: float, default: float,
              nearest_sample: bool, step: int, keep_pre: bool,
              bone_priority: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan-convert the cells of a box of the weight grid into the box of ``out_shape`` voxels of
    the output grid from voxel ``out_start`` (zyx): image, status and (with ``keep_pre``) the
    physical pre-images there.

    The box holds ``active.shape`` cells from cell ``c0`` (zyx); the weights are read only in
    ``active`` cells (with their far faces), and only the ``scanned`` cells (all active ones when
    None) are scan converted.  A scanned cell's plan and fine corners depend on its neighbours'
    plans, so its neighbours must be active for the result to be the whole grid's.  Every index
    is the whole grids' (only the arrays are boxes), so the arithmetic is the whole grid's too.
    """
    wfull = np.asarray(weights.grid.shape, np.int64)
    wtp, wpi = weights.grid.to_phys[:3].copy(), weights.grid.to_index[:3].copy()
    wlay, widx, wval = weights.layout, weights.idx, weights.w
    rlay, rfull = rest.layout, np.asarray(rest.grid.shape, np.int64)
    rpi = rest.grid.to_index[:3].copy()
    opm, oti = out_grid.to_phys[:3].copy(), out_grid.to_index[:3].copy()
    pout = np.ascontiguousarray(out_grid.to_index[:3, :3])
    code = BLENDS.index(blend)
    fwd, inv, dq = mats.forward, mats.inverse, mats.dual_quat
    lattice, cells, fine_nodes, scan = _SCAN_KERNELS[bool(parallel)]
    blended = (step, wfull, wtp, wlay, widx, wval, fwd, dq, code, oti, c0, active)
    images, bones = lattice((True, True, True), *blended)  # the cells' corners
    faces = tuple(a for normal in ((True, False, False), (False, True, False), (False, False, True))
                  for a in lattice(normal, *blended))  # the test voxels of their faces
    err, rigid, bone_a, bone_b, klass, changes = cells(step, images, bones, faces, wfull, wtp, wlay, widx, wval, fwd,
                                                       dq, code, oti, rest.body, rlay, rfull, rpi, rest.same_grid, c0,
                                                       active)
    plan = _cell_plan(err, rigid, klass, changes, step=step, tolerance=tolerance, max_residual=max_residual)
    scanned = active != 0 if scanned is None else scanned & (active != 0)
    # C order whatever the count (argwhere's own is Fortran order): one numba compile, not two
    fine_cells = np.ascontiguousarray(np.argwhere((plan == _FINE) & scanned), dtype=np.int64)
    fine_step = max(step // _SCAN_SPLIT, 1)
    fine, fine_err, fine_changes = fine_nodes(step, fine_step, plan, fine_cells, images, wfull, wtp, wlay, widx, wval,
                                              fwd, dq, code, oti, c0)
    fine_polish = (fine_err > _SCAN_LINEAR * tolerance) | fine_changes
    plan[~scanned] = _SKIP  # after the fine corners, which look at the neighbours' plans
    affine = _affine_budget(plan, err, klass, tolerance=tolerance, max_residual=max_residual)
    fine_slot = np.full(plan.shape, -1, np.int64)
    fine_slot[tuple(fine_cells.T)] = np.arange(len(fine_cells))
    out = np.full(out_shape, default, np.float32)
    status = np.zeros(out_shape, np.uint8)
    pre = np.zeros((*out_shape, 3) if keep_pre else (1, 1, 1, 3))
    previous_chunksize = numba.set_parallel_chunksize(1) if parallel else None  # slabs differ in cost
    try:
        scan(out, status, pre, bool(keep_pre), step, fine_step, images, fine, fine_polish, fine_slot, plan, affine, rigid,
             bone_a, bone_b, klass, _read_only(rest.image), rest.body, rlay, rfull, rpi, bool(nearest_sample), float(default),
             bool(bone_priority), opm, oti, pout, wtp, wpi, wfull, wlay, widx, wval, fwd, inv, dq, code,
             float(tolerance), _SCAN_AIR * float(max_residual), float(max_residual), int(iterations), c0,
             np.asarray(out_start, np.int64), bool(rest.dense))
    finally:
        if previous_chunksize is not None:
            numba.set_parallel_chunksize(previous_chunksize)
    return out, status, pre


def _cell_plan(err: np.ndarray, rigid: np.ndarray, klass: np.ndarray, support_changes: np.ndarray, *, step: int,
               tolerance: float, max_residual: float) -> np.ndarray:
    """The scan conversion's plan of every cell from its affine error (output voxels), rigid bone,
    body class and whether its weights' support changes (see :mod:`volpipe.scan_conversion`)."""
    plan = np.full(err.shape, _LINEAR, np.uint8)
    curved = (err > _SCAN_LINEAR * tolerance) & (rigid < 0)
    air = klass == _AIR
    plan[curved & ~air] = _POLISH
    if step > 1:  # cut in sub-cells, which are polished where they still bend
        plan[curved & ~air & (err > max_residual)] = _FINE
    # in the air the affine pre-images are kept only with a margin for the error between the test
    # voxels, and where the weights hold the same bones throughout (else they bend in between)
    plan[air & ((err > _SCAN_AIR_KEPT * max_residual) | support_changes) & (rigid < 0)] = _POLISH
    plan[air & (err > _SCAN_AIR * max_residual) & (rigid < 0)] = _SKIP
    return plan


def _affine_budget(plan: np.ndarray, err: np.ndarray, klass: np.ndarray, *, tolerance: float,
                   max_residual: float) -> np.ndarray:
    """Per cell, how far (output voxels) one affine map of the whole cell may stray from its corners
    in the scan conversion (:func:`volpipe.scan_conversion._cell_region`), or -1: the tetrahedra are
    scanned.  Only linear cells take one, within ``_SCAN_AFFINE`` of what their plan leaves of the
    affine error they may have (a cell in the air ``_SCAN_AIR_KEPT * max_residual``, else
    ``_SCAN_LINEAR * tolerance``) after the one measured."""
    allowed = np.where(klass == _AIR, _SCAN_AIR_KEPT * float(max_residual), _SCAN_LINEAR * float(tolerance))
    budget = np.maximum(_SCAN_AFFINE * (allowed - err), 0.0)
    return np.where(plan == _LINEAR, budget, -1.0)  # float64


def _empty_boxes(nbones: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-bone (lo, hi) index boxes that hold nothing yet (lo > hi), to be grown."""
    return (np.full((nbones, 3), np.iinfo(np.int64).max, np.int64), np.full((nbones, 3), -1, np.int64))


def _rigid_boxes(one_hot_lo: np.ndarray, one_hot_hi: np.ndarray, mats: _BoneMatrices, w_grid: _Grid,
                 out_grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Output-grid index boxes (zyx, inclusive) of each bone's posed one-hot voxels.

    An output voxel in bone b's box is a candidate for bone priority: where the blended mapping
    folds (a finger flexed against the palm) an output voxel can have several pre-images, and the
    one in a posed bone wins (bone is solid), namely ``T_b^-1 y`` when the weight voxel nearest
    it is one-hot of b (the box grows by one voxel: the half voxel out to the bone's faces, and
    the surface layer that the fixed point solves from ``T_b^-1 y``).
    """
    rigid_lo, rigid_hi = _empty_boxes(one_hot_lo.shape[0])
    for b in range(one_hot_lo.shape[0]):
        if one_hot_hi[b, 0] < 0:
            continue
        fwd = np.vstack([mats.forward[b], [0, 0, 0, 1]])
        lo, hi = _mapped_box((one_hot_lo[b] - 1)[::-1], (one_hot_hi[b] + 1)[::-1],
                             out_grid.to_index @ fwd @ w_grid.to_phys)  # output (x, y, z)
        rigid_lo[b], rigid_hi[b] = lo[::-1], hi[::-1]
    return rigid_lo, rigid_hi


def _mapped_box(lo: np.ndarray, hi: np.ndarray, to_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The integer box (x, y, z: floor of the least, ceiling of the greatest) that holds the 8
    corners of the box [lo, hi] (x, y, z) mapped by ``to_out`` (a 3 x 4 or 4 x 4 matrix of
    homogeneous points)."""
    corners = np.array([[x, y, z, 1.0] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    mapped = (to_out @ corners.T)[:3].T
    return np.floor(mapped.min(axis=0)).astype(np.int64), np.ceil(mapped.max(axis=0)).astype(np.int64)


def _coarse_arrays(start: tuple[int, int, int], stop: tuple[int, int, int],
                   full: tuple[int, int, int], step: int) -> tuple[np.ndarray, ...]:
    """Node pre-images, node status, cell flags and node offset for output voxels [start, stop).

    Node k of an axis sits at voxel ``min(k * step, n - 1)``; cell k spans nodes k and k + 1.
    """
    if step <= 1:
        return (np.zeros((1, 1, 1, 3)), np.zeros((1, 1, 1), np.uint8), np.zeros((1, 1, 1), np.uint8),
                np.zeros(3, np.int64))
    koff = np.array([a // step for a in start], np.int64)
    ncell = tuple(int((b - 1) // step + 1 - k) for b, k in zip(stop, koff, strict=True))
    nnode = tuple(n + 1 for n in ncell)
    return (np.zeros((*nnode, 3)), np.zeros(nnode, np.uint8), np.zeros(ncell, np.uint8), koff)


def _needs_field(blend: str, weight_interpolation: str, coarse: int) -> bool:
    """Whether the kernel reads per-voxel blend matrices (flat, (N, 12)) rather than blending the
    weights where it needs them: for trilinear linear blending without coarse nodes, where most
    voxels evaluate the blend, so that the field pays."""
    return blend == "linear" and weight_interpolation == "linear" and coarse <= 1


def _blend_name(code: int) -> str:
    return BLENDS[code]


def _image_like(array: np.ndarray, grid_image: sitk.Image) -> sitk.Image:
    img = sitk.GetImageFromArray(array)
    img.SetOrigin(grid_image.GetOrigin())
    img.SetSpacing(grid_image.GetSpacing())
    img.SetDirection(grid_image.GetDirection())
    return img


def _image_from_geometry(array: np.ndarray, geom: Mapping[str, Any]) -> sitk.Image:
    img = sitk.GetImageFromArray(array)
    img.SetOrigin(tuple(float(v) for v in geom["origin"]))
    img.SetSpacing(tuple(float(v) for v in geom["spacing"]))
    img.SetDirection(tuple(float(v) for v in geom["direction"]))
    return img


def _hard_assignment(labels_or_weights: Any, bone_labels: Mapping[str, int] | None) -> _HardAssignment:
    """Every rest voxel's bone, the nearest bone (label map) or the largest weight's (weights), and
    whether it is bone."""
    if isinstance(labels_or_weights, sitk.Image):
        if bone_labels is None:
            raise InputError("piecewise_rigid: a label map needs 'bone_labels' (label value per bone name)")
        import scipy.ndimage as ndi

        lab = sitk.GetArrayFromImage(labels_or_weights).astype(np.int64)
        bones = list(bone_labels)
        lut = np.full(int(max(lab.max(), max(bone_labels.values()))) + 1, -1, np.int64)
        for j, b in enumerate(bones):
            lut[int(bone_labels[b])] = j
        bone_of = lut[lab]
        if np.all(bone_of < 0):
            raise InputError("piecewise_rigid: the label map holds none of the bones' labels")
        spacing = labels_or_weights.GetSpacing()[::-1]
        _, near = ndi.distance_transform_edt(bone_of < 0, sampling=spacing, return_indices=True)
        nearest = bone_of[tuple(near)]
        solid = bone_of >= 0
        geometry = image_geometry(labels_or_weights)
    else:
        idx, w = _check_weight_arrays(labels_or_weights)
        bones = list(labels_or_weights.bones)
        from volpipe.weights import _one_hot

        nearest = np.take_along_axis(idx, np.argmax(w, axis=-1)[..., None], axis=-1)[..., 0]
        solid = _one_hot(w)
        geometry = labels_or_weights.geometry
    return _HardAssignment(bone=nearest.astype(np.int64), solid=solid, bones=bones, geometry=geometry)


@dataclass(frozen=True)
class _HardAssignment:
    """The piecewise-rigid baseline's bone (index into ``bones``) of every rest voxel, on the grid
    of ``geometry``, and whether it is bone (one-hot weights, or a voxel of the label map)."""

    bone: np.ndarray
    solid: np.ndarray
    bones: list[str]
    geometry: dict


def _boxes_from_presence(pres: np.ndarray, offset: np.ndarray, shape: tuple[int, int, int],
                         block: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Grow the (J, 3) xyz index boxes ``lo``/``hi`` with the blocks of ``pres`` (in place)."""
    for j in range(pres.shape[-1]):
        where = np.argwhere(pres[..., j])
        if not len(where):
            continue
        start = offset + where.min(axis=0) * block
        stop = np.minimum(offset + (where.max(axis=0) + 1) * block, np.asarray(shape)) - 1
        lo[j] = np.minimum(lo[j], start[::-1])
        hi[j] = np.maximum(hi[j], stop[::-1])


def _influence_boxes(idx: np.ndarray, w: np.ndarray, nbones: int,
                     block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-bone bounding boxes (xyz voxel indices, inclusive) of the blocks where it has weight,
    and that presence map ((BZ, BY, BX, J) bool, blocks of ``block`` voxels)."""
    lo, hi = _empty_boxes(nbones)
    presence = _presence(idx, w, nbones, block)
    _boxes_from_presence(presence, np.zeros(3, np.int64), idx.shape[:3], block, lo, hi)
    return lo, hi, presence


class _WeightSurvey(NamedTuple):
    """What :func:`_survey_weights` needs of a chunked run (``run``, its token): the weight store,
    its bone count, the tile edge (voxels) and, for the scan conversion, what the reach of the
    cells takes (weight and output geometries, bone matrices, blend code and coarse step), else
    None (the fixed point: then where each bone has weight, which it reads, see ``influence``)."""

    run: str
    weights_path: str
    nbones: int
    tile: int
    reach: tuple[Mapping[str, Any], Mapping[str, Any], _BoneMatrices, int, int] | None

    @property
    def influence(self) -> bool:
        """Whether to find where each bone has weight: for the fixed point, which has no reach."""
        return self.reach is None


def _survey_weights(survey: _WeightSurvey, shape: tuple[int, int, int], scheduler: Any) -> tuple[Any, Any]:
    """One pass over the tiles of a weights store (a dask task each, :func:`_survey_tile`: memory
    bounded by a few tiles, whatever the volume): with ``survey.influence``, the per-bone boxes
    (xyz voxel indices, inclusive) of the tiles where it has weight, the boxes of its one-hot
    voxels (zyx, inclusive) and the presence map ((TZ, TY, TX, J) bool), else None; with
    ``survey.reach``, :func:`_scan_reach` of its tiles' results, else None."""
    import dask

    tile = survey.tile
    tiles = tuple(-(-int(n) // tile) for n in shape)
    results = _compute([dask.delayed(_survey_tile)(t, survey) for t in np.ndindex(*tiles)], scheduler)
    influence = None
    if survey.influence:
        lo, hi = _empty_boxes(survey.nbones)
        olo, ohi = _empty_boxes(survey.nbones)
        presence = np.zeros((*tiles, survey.nbones), np.bool_)
        for t, (pres, tile_lo, tile_hi, _) in zip(np.ndindex(*tiles), results, strict=True):
            presence[t] = pres
            np.minimum(olo, tile_lo, out=olo)
            np.maximum(ohi, tile_hi, out=ohi)
        _boxes_from_presence(presence, np.zeros(3, np.int64), shape, tile, lo, hi)
        influence = (lo, hi, olo, ohi, presence)
    reach = None
    if survey.reach is not None:
        reach = _scan_reach([r[3] for r in results], tiles, shape, tile, survey.reach[4])
    return influence, reach


def _survey_tile(t: tuple[int, ...], survey: _WeightSurvey) -> tuple[Any, Any, Any, Any]:
    """One task of :func:`_survey_weights`: weight tile ``t`` (zyx) read once, its bone indices
    checked; with ``survey.influence``, whether each bone has weight in it ((J,) bool) and the
    boxes of each bone's one-hot voxels there (zyx, (J, 3) lo and hi), else None each; with
    ``survey.reach``, :func:`_tile_reach`, else None."""
    import zarr

    store = _OPENED.get(survey.run, "survey weights", lambda: zarr.open_group(store=survey.weights_path, mode="r"))
    n = np.asarray(store["indices"].shape[:3])
    a = np.asarray(t) * survey.tile
    b = np.minimum(a + survey.tile, n)
    box = tuple(slice(int(x), int(y)) for x, y in zip(a, b, strict=True))
    idx = np.asarray(store["indices"][box], np.uint8)
    if idx.size and int(idx.max()) >= survey.nbones:
        raise InputError(f"weights store {survey.weights_path}: bone index {int(idx.max())} out of range for "
                         f"{survey.nbones} bones (in the tile of voxels {a.tolist()} to {(b - 1).tolist()}, zyx)")
    w = np.asarray(store["weights"][box], np.float32)
    presence = lo = hi = None
    if survey.influence:
        presence = _presence(idx, w, survey.nbones, survey.tile)[0, 0, 0]
        lo, hi = _empty_boxes(survey.nbones)
        _grow_one_hot_boxes(_one_hot_map(idx, w), a.astype(np.int64), lo, hi)
    reach = None
    if survey.reach is not None:
        w_geom, out_geom, mats, blend, step = survey.reach
        reach = _tile_reach(idx, w, a, w_geom, out_geom, mats, blend, step, survey.tile)
    return presence, lo, hi, reach


# ============================================================================ chunked path
def _open_group(p: Path, what: str) -> Any:
    import zarr

    if not p.exists():
        raise InputError(f"{what} {p} not found")
    try:
        return zarr.open_group(store=str(p), mode="r")
    except Exception as exc:  # zarr raises many types for a damaged store
        raise InputError(f"{what} {p} is not a readable zarr group: {exc}") from exc


def _store_geometry(group: Any, p: Path, what: str) -> dict[str, Any]:
    geom = group.attrs.get("geometry")
    if not isinstance(geom, dict) or any(k not in geom for k in ("size", "spacing", "origin", "direction")):
        raise InputError(f"{what} {p} has no complete 'geometry' attribute (size, spacing, origin, direction)")
    return dict(geom)


def _write_ome_attrs(group: Any, geom: Mapping[str, Any], *, name: str, label: bool = False) -> None:
    """OME-Zarr 0.5 ``multiscales`` (one level, per-axis scale + translation) and ``geometry``."""
    spacing = [float(v) for v in geom["spacing"]][::-1]
    origin = [float(v) for v in geom["origin"]][::-1]
    ome: dict[str, Any] = {
        "version": "0.5",
        "multiscales": [{
            "name": name,
            "axes": [{"name": a, "type": "space", "unit": "millimeter"} for a in ("z", "y", "x")],
            "datasets": [{"path": "0", "coordinateTransformations": [
                {"type": "scale", "scale": spacing},
                {"type": "translation", "translation": origin},
            ]}],
        }],
    }
    if label:
        ome["image-label"] = {"version": "0.5", "colors": [{"label-value": 1, "rgba": [0, 255, 0, 255]}]}
    group.attrs.update({
        "ome": ome,
        "space": SPACE,
        "geometry": json.loads(json.dumps(dict(geom), default=float)),
    })


def _block_tiles(corners_phys: np.ndarray, mats: _BoneMatrices, lo: np.ndarray, hi: np.ndarray,
                 presence: np.ndarray, grid: _Grid, tile: int, pad: int) -> np.ndarray:
    """Tiles (zyx tile indices, (N, 3)) of the weight grid that may hold pre-images of a block.

    For every bone, the tiles met by the bone's inverse motion of the block (``pad`` voxels
    around it) where that bone has weight: the kernel starts bone j only in such tiles, and a
    solve that walks out of them marks its voxel missing, which grows ``pad``.
    """
    shape = np.asarray(grid.shape[::-1])  # x, y, z
    chosen = np.zeros(presence.shape[:3], bool)
    for j in range(mats.forward.shape[0]):
        if hi[j, 0] < 0:
            continue
        pre = corners_phys @ mats.inverse[j, :, :3].T + mats.inverse[j, :, 3]
        u = pre @ grid.to_index[:3, :3].T + grid.to_index[:3, 3]  # xyz continuous index
        ulo = np.maximum(u.min(axis=0) - pad - 1, lo[j] - 1)
        uhi = np.minimum(u.max(axis=0) + pad + 1, hi[j] + 1)
        if np.any(uhi < ulo) or np.any(uhi < 0) or np.any(ulo > shape - 1):
            continue
        t0 = (np.clip(np.floor(ulo), 0, shape - 1).astype(np.int64) // tile)[::-1]
        t1 = (np.clip(np.ceil(uhi), 0, shape - 1).astype(np.int64) // tile)[::-1] + 1
        box = tuple(slice(int(a), int(b)) for a, b in zip(t0, t1, strict=True))
        chosen[box] |= presence[box + (j,)]
    return np.argwhere(chosen)


@dataclass(frozen=True)
class _TileSource:
    """What the tiles of a chunked run are decoded from: the weight store's opened arrays on a
    grid of ``shape`` voxels (zyx) in tiles of ``tile`` voxels, with the rest image's and the body
    mask's (``rest``, ``body``) when they share that grid, and the bones' base -> pose matrices
    (``forward``) when the kernel reads a per-voxel blend field (:func:`_needs_field`);
    ``one_hot``: whether the tiles carry one-hot codes (the fixed point's kernel reads them, the
    scan conversion does not)."""

    shape: tuple[int, int, int]
    tile: int
    indices: Any
    weights: Any
    rest: Any = None
    body: Any = None
    forward: np.ndarray | None = None
    one_hot: bool = True

    @property
    def k(self) -> int:
        return int(self.indices.shape[3])

    @property
    def tile_bytes(self) -> int:
        """Bytes of one tile in the pool: weights, indices, one-hot codes (with ``one_hot``), then
        the rest image, body mask and blend field that it carries."""
        per_voxel = 4 * self.k + self.k + (1 if self.one_hot else 0)
        per_voxel += 4 if self.rest is not None else 0
        per_voxel += 1 if self.rest is not None and self.body is not None else 0
        per_voxel += 4 * 12 if self.forward is not None else 0
        return self.tile ** 3 * per_voxel

    def decode(self, key: tuple[int, int, int]) -> tuple[np.ndarray, ...]:
        """Tile ``key`` (zyx tile index): indices, weights, one-hot codes (with ``one_hot``), then
        the rest image and body mask (on a shared grid) and the blend field (with ``forward``),
        each (*tile box, ...)."""
        g0 = np.asarray(key) * self.tile
        g1 = np.minimum(g0 + self.tile, self.shape)
        src = tuple(slice(int(a), int(b)) for a, b in zip(g0, g1, strict=True))
        ti = np.asarray(self.indices[src], dtype=np.uint8)
        tw = np.asarray(self.weights[src], dtype=np.float32)
        arrays = [ti, tw] + ([_one_hot_map(ti, tw)] if self.one_hot else [])
        if self.rest is not None:
            arrays.append(np.asarray(self.rest[src], dtype=np.float32))
            if self.body is not None:
                arrays.append(np.asarray(self.body[src], dtype=np.uint8))
        if self.forward is not None:
            arrays.append(_matrix_field(ti, tw, self.forward))
        return tuple(arrays)


@dataclass(frozen=True)
class _TileArrays:
    """A chunked block's view of the tile pool (:meth:`_TilePool.acquire`): flat arrays in the
    tile-major layout of the whole weight grid, the block's own tiles marked in its own one-hot
    map (every other tile reads as not loaded, whatever the pool holds for other blocks)."""

    layout: _Layout  # of the whole weight grid (the rest grid too when shared)
    idx: np.ndarray  # (N, k) uint8 bone indices
    w: np.ndarray  # (N, k) float32 weights
    onehot: np.ndarray  # (N,) uint8 one-hot codes of the block's tiles, _NOT_LOADED elsewhere (else empty)
    rest: np.ndarray | None  # (N,) float32 rest image on a shared grid, else None
    body: np.ndarray  # (N,) uint8 body mask on a shared grid with a body mask, else empty
    field: np.ndarray  # (N, 12) float32 blend matrices when the kernel reads them, else (0, 12)

    def per_tile(self) -> list[np.ndarray]:
        """The arrays that hold data of each tile, in the order of :meth:`_TileSource.decode`."""
        arrays = [self.idx, self.w, self.onehot, self.rest, self.body, self.field]
        return [a for a in arrays if a is not None and a.size]


class _TilePool:
    """Decoded tiles of one chunked run's stores, shared by the blocks that this process runs,
    in flat tile-major arrays over the whole weight grid (:func:`_tiled_layout`), so that a tile
    has one place and blocks read it there, copying nothing but its one-hot codes (the fixed
    point's; the scan conversion's tiles have none).

    The arrays are anonymous memory that becomes resident only where tiles are written
    (:func:`_lazy_zeros`).  The pool holds at most ``limit`` bytes of tiles: a block pins its tiles
    while it runs (:meth:`acquire`, :meth:`release`), tiles no block pins leave least recently used
    first (their pages given back), and a block whose new tiles do not fit beside the pinned ones
    waits for them to be released (one that does not fit even alone runs when it is alone).
    Neighbouring output blocks read mostly the same tiles, and decoding a tile costs far more than
    the kernel spends in it, so each tile is decoded about once while it stays in use.

    A new run (``run``, a token of :func:`deform_chunked`'s call) waits until no block of the
    previous run pins tiles, then empties the pool; :meth:`forget` empties it at a run's end.
    """

    def __init__(self, limit: int) -> None:
        import threading
        from collections import OrderedDict

        self.limit = int(limit)
        self.held = 0  # bytes of the tiles loaded or being loaded
        self._run = ""
        self._arrays: _TileArrays | None = None
        self._source: _TileSource | None = None
        self._slots = np.zeros((0, 0, 0), np.int64)  # tile (zyx) -> its slot in the arrays
        self._loaded: dict[tuple[int, int, int], bool] = {}  # tile -> decoded (False: being decoded)
        self._pins: dict[tuple[int, int, int], int] = {}
        self._idle: OrderedDict[tuple[int, int, int], None] = OrderedDict()  # loaded, unpinned; oldest first
        self._cond = threading.Condition()

    def capacity(self, source: _TileSource) -> int:
        """Tiles of ``source`` that fit in the pool."""
        return self.limit // source.tile_bytes

    def acquire(self, run: str, tiles: np.ndarray, source: _TileSource) -> _TileArrays:
        """Pin ``tiles`` (zyx tile indices, (N, 3)) of run ``run``, decoding those not in the pool,
        and return the block's view of them; :meth:`release` them when the block is done."""
        keys = _tile_keys(tiles)
        wanted = set(keys)
        nbytes = source.tile_bytes
        with self._cond:
            while run != self._run and self._pins:  # the previous run's blocks still hold tiles
                self._cond.wait()
            if run != self._run:
                self._empty(run, source)
            while True:
                new = [key for key in keys if key not in self._loaded]
                spare = sum(1 for key in self._idle if key not in wanted)
                if self.held + (len(new) - spare) * nbytes <= self.limit or not self._pins:
                    break
                self._cond.wait()
            for key in list(self._idle):
                if self.held + len(new) * nbytes <= self.limit:
                    break
                if key not in wanted:
                    self._evict(key)
            for key in new:
                self._loaded[key] = False
            self.held += len(new) * nbytes
            for key in keys:
                self._pins[key] = self._pins.get(key, 0) + 1
                self._idle.pop(key, None)
            arrays = self._arrays
        assert arrays is not None
        try:
            for key in new:  # outside the lock: threads decode in parallel
                self._store(arrays, key, source.decode(key))
        except BaseException:
            with self._cond:
                for key in new:
                    del self._loaded[key]
                self.held -= len(new) * nbytes
                self._unpin(keys)
            raise
        with self._cond:
            for key in new:
                self._loaded[key] = True
            self._cond.notify_all()
            while not all(self._loaded.get(key, True) for key in keys):  # decoded by another block
                self._cond.wait()
            missing = [key for key in keys if key not in self._loaded]
            if missing:
                self._unpin(keys)
        if missing:
            raise RuntimeError(f"tiles {missing} of the weight store failed to decode in another block")
        if not arrays.onehot.size:  # a source without one-hot codes
            return arrays
        onehot = _lazy_zeros(arrays.onehot.shape, np.uint8)  # _NOT_LOADED but for the block's tiles
        for key in keys:
            part = self._part(key)
            onehot[part] = arrays.onehot[part]
        return dataclasses.replace(arrays, onehot=onehot)

    def release(self, run: str, tiles: np.ndarray) -> None:
        """Unpin ``tiles`` of run ``run`` (a block's end)."""
        with self._cond:
            if run == self._run:
                self._unpin(_tile_keys(tiles))

    def forget(self, run: str) -> None:
        """Drop the tiles of ``run`` (its end), unless its blocks still pin some."""
        with self._cond:
            if run == self._run and not self._pins:
                self._empty("", None)

    def _unpin(self, keys: list[tuple[int, int, int]]) -> None:
        for key in keys:
            self._pins[key] -= 1
            if not self._pins[key]:
                del self._pins[key]
                if key in self._loaded:
                    self._idle[key] = None
        self._cond.notify_all()

    def _part(self, key: tuple[int, int, int]) -> slice:
        """Elements of tile ``key``: the tile's voxels in C order from its slot's first element."""
        assert self._source is not None
        cube = self._source.tile ** 3
        first = int(self._slots[key]) * cube
        return slice(first, first + cube)

    def _store(self, arrays: _TileArrays, key: tuple[int, int, int], values: tuple[np.ndarray, ...]) -> None:
        assert self._source is not None
        tile = self._source.tile
        part = self._part(key)
        sub = tuple(slice(0, n) for n in values[0].shape[:3])
        for target, value in zip(arrays.per_tile(), values, strict=True):
            target[part].reshape((tile,) * 3 + target.shape[1:])[sub] = value

    def _evict(self, key: tuple[int, int, int]) -> None:
        assert self._arrays is not None
        part = self._part(key)
        for array in self._arrays.per_tile():
            _drop_pages(array, part)
        del self._loaded[key]
        self._idle.pop(key, None)
        self.held -= self._source.tile_bytes if self._source is not None else 0

    def _empty(self, run: str, source: _TileSource | None) -> None:
        self._loaded.clear()
        self._idle.clear()
        self.held = 0
        self._run = run
        self._source = source
        self._arrays = None
        if source is None:
            return
        layout = _tiled_layout(source.shape, source.tile, (0, 0, 0))
        self._slots = _tile_slots(layout, source.tile)
        n = self._slots.size * source.tile ** 3
        shared = source.rest is not None
        self._arrays = _TileArrays(
            layout, _lazy_zeros((n, source.k), np.uint8), _lazy_zeros((n, source.k), np.float32),
            _lazy_zeros((n if source.one_hot else 0,), np.uint8), _lazy_zeros((n,), np.float32) if shared else None,
            _lazy_zeros((n if shared and source.body is not None else 0,), np.uint8),
            _lazy_zeros((n if source.forward is not None else 0, 12), np.float32),
        )


_TILES = _TilePool(_TILE_POOL_BYTES)


class _RunObjects:
    """Objects that the tasks of a chunked run share in one process, made once: the stores'
    opened groups and arrays (opening a zarr store reads its metadata, which took about a tenth
    of a task's time).  Entries of the ``keep`` latest runs are kept (a distributed worker is not
    told when a run ends); :meth:`forget` drops a run's."""

    def __init__(self, keep: int) -> None:
        import threading

        self.keep = int(keep)
        self._runs: dict[str, dict[str, Any]] = {}  # oldest run first
        self._lock = threading.Lock()

    def get(self, run: str, key: str, make: Any) -> Any:
        """Run ``run``'s object ``key``, made by ``make()`` the first time (once: the tasks that
        want it meanwhile wait for it)."""
        with self._lock:
            objects = self._runs.get(run)
            if objects is None:
                objects = self._runs[run] = {}
                while len(self._runs) > self.keep:
                    del self._runs[next(iter(self._runs))]
            if key not in objects:
                objects[key] = make()
            return objects[key]

    def forget(self, run: str) -> None:
        with self._lock:
            self._runs.pop(run, None)


_OPENED = _RunObjects(keep=2)


def _tile_keys(tiles: np.ndarray) -> list[tuple[int, int, int]]:
    """The distinct tiles of ``tiles`` (zyx tile indices, (N, 3)) as keys, in their order."""
    return list(dict.fromkeys(tuple(int(v) for v in t) for t in tiles))


def _tile_slots(layout: _Layout, tile: int) -> np.ndarray:
    """Slot of every tile (zyx tile index -> int) of a tile-major layout (:func:`_tiled_layout`):
    the element of the tile's first voxel, from the layout's own tables, over the tile's size."""
    tz, ty, tx = np.meshgrid(*(np.arange(0, len(axis), tile) for axis in (layout.z, layout.y, layout.x)),
                             indexing="ij")
    return (layout.z[tz] + layout.y[ty] + layout.x[tx]) // tile ** 3


def _flagged_tiles(flags: np.ndarray, layout: _Layout, tile: int) -> np.ndarray:
    """Tiles (zyx tile indices, (N, 3)) whose slot is flagged in ``flags`` (one per slot)."""
    return np.argwhere(flags[_tile_slots(layout, tile)] != 0)


def _lazy_zeros(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """Zeros whose memory becomes resident only in the pages written: private anonymous memory
    without transparent huge pages (numpy asks for huge pages for large arrays, and then every tile
    written into the tile pool would make whole 2 MiB pages resident), reserving no swap (so that a
    pool over a large grid is address space, not a commitment)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if nbytes == 0:
        return np.zeros(shape, dtype)
    buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | _MAP_NORESERVE)
    if hasattr(mmap, "MADV_NOHUGEPAGE"):
        buf.madvise(mmap.MADV_NOHUGEPAGE)
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _drop_pages(array: np.ndarray, part: slice) -> None:
    """Give back the memory of elements ``part`` of a :func:`_lazy_zeros` array (its whole pages,
    which read as zeros again)."""
    buf: Any = array
    while buf is not None and not isinstance(buf, mmap.mmap):  # views, then the memoryview of the mmap
        buf = buf.obj if isinstance(buf, memoryview) else getattr(buf, "base", None)
    if buf is None or not hasattr(mmap, "MADV_DONTNEED"):
        return
    per = array.itemsize * int(np.prod(array.shape[1:]))
    start = -(-part.start * per // mmap.PAGESIZE) * mmap.PAGESIZE
    stop = part.stop * per // mmap.PAGESIZE * mmap.PAGESIZE
    if stop > start:
        buf.madvise(mmap.MADV_DONTNEED, start, stop - start)


def _rest_region(grid: _Grid, w_grid: _Grid, w_start: np.ndarray, w_stop: np.ndarray,
                 pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Index box (zyx start, stop) of the rest grid covering a box of the weight grid."""
    zyx = np.array([[z, y, x] for z in (w_start[0], w_stop[0]) for y in (w_start[1], w_stop[1])
                    for x in (w_start[2], w_stop[2])], float)
    phys = zyx[:, ::-1] @ w_grid.to_phys[:3, :3].T + w_grid.to_phys[:3, 3]
    u = phys @ grid.to_index[:3, :3].T + grid.to_index[:3, 3]
    shape = np.asarray(grid.shape[::-1])
    start = np.clip(np.floor(u.min(axis=0)) - pad, 0, shape).astype(np.int64)
    stop = np.clip(np.ceil(u.max(axis=0)) + 1 + pad, 0, shape).astype(np.int64)
    return start[::-1], stop[::-1]


def _chunk_order(shape: tuple[int, ...], chunks: int) -> np.ndarray:
    """The chunks (cubes of edge ``chunks``) of a (z, y, x) array of ``shape``, as
    chunk indices (N, 3), in Morton order (bits of z, y and x interleaved): chunks close in the
    order are close in space, on every axis."""
    n = [max(-(-int(s) // chunks), 1) for s in shape]
    index = np.indices(n).reshape(3, -1).T
    code = np.zeros(len(index), np.int64)
    for bit in range(max(n).bit_length()):
        for axis in range(3):
            code |= ((index[:, axis] >> bit) & 1) << (3 * bit + 2 - axis)
    return index[np.argsort(code, kind="stable")]


def _deform_and_store(chunk_index: np.ndarray, *, params: dict[str, Any], out_path: str,
                      chunks: int) -> np.ndarray:
    """One task of :func:`deform_chunked`: deform the output chunk of ``chunk_index`` ((1, 3),
    zyx), write it to the output store's image and valid arrays; returns its count of valid
    voxels, shape (1,)."""
    import zarr

    def arrays() -> tuple[Any, Any]:
        group = zarr.open_group(store=out_path, mode="r+")
        return group["0"], group["labels/valid/0"]

    image, valid_array = _OPENED.get(params["run"], out_path, arrays)
    start = tuple(int(c) * chunks for c in chunk_index[0])
    stop = tuple(min(a + chunks, n) for a, n in zip(start, image.shape, strict=True))
    out = _deform_block(params, start, stop)
    where = tuple(slice(a, b) for a, b in zip(start, stop, strict=True))
    valid = np.isfinite(out)
    image[where] = np.where(valid, out, np.float32(params["default"]))
    valid_array[where] = valid.astype(np.uint8)
    return np.full(1, int(np.count_nonzero(valid)), np.int64)


def _deform_block(params: dict[str, Any], start: tuple[int, int, int], stop: tuple[int, int, int]) -> np.ndarray:
    """Deform the output block [start, stop) (voxels, zyx); NaN marks voxels without a pre-image.

    Reads the weight tiles of :func:`_block_tiles` (not their whole bounding box: bones that move
    far apart would make it many times the block) and the rest image of the same tiles when it
    shares the weights' grid (the workflow's case; otherwise the rest box under them), through
    the process's tile pool (:class:`_TilePool`, ``_TILE_POOL_BYTES``), which the blocks that
    follow share.  A voxel or node whose solve needs a tile that was not read names it (the
    kernel flags it), and the block is computed again with the named tiles added, up to
    ``_MAX_PASSES`` times (far from the hand, where the weights blend distant bones, pre-images
    lie between the bones' inverse motions, in tiles that no bone's margin reaches); misses that
    name no tile (the rest box off a shared grid) grow the margin instead (``pad``, times 4 up to
    ``_MAX_GROW``); a voxel that still misses then gets no pre-image.  A block that needs more
    tiles than the pool holds is halved across its rows (along z or y, at coarse-cell boundaries,
    so that every node row keeps its warm-start chain: the halves give the block's result wherever
    their own tiles hold the solves) and the halves are computed one after the other (one cell
    row that still needs more runs alone, beyond the pool's limit).  So a process holds about the
    pool's bytes of tiles, whatever the volume.
    """
    context = _BlockContext.open(params)
    out, status = (_scan_region if params["scan"] else _deform_region)(context, start, stop)
    out[status != _VALID] = np.nan
    return out


@dataclass(frozen=True)
class _BlockContext:
    """What every region of a chunked block reads: the run's parameters, grids and the stores'
    arrays (opened once per process and run, :data:`_OPENED`: opening a zarr array reads its
    metadata, which costs more than decoding a tile), the tiles' source for the pool and the rest
    image's array when it does not share the weights' grid."""

    params: dict[str, Any]
    out_grid: _Grid
    rest_grid: _Grid
    w_grid: _Grid
    source: _TileSource
    rest: Any  # the rest image's array, read box by box off a shared grid (else None)
    body: Any  # its body mask's array there (else None)

    @classmethod
    def open(cls, params: dict[str, Any]) -> _BlockContext:
        """The run's context, opened once per process and run (:data:`_OPENED`)."""
        return _OPENED.get(params["run"], "context", lambda: cls._open(params))

    @classmethod
    def _open(cls, params: dict[str, Any]) -> _BlockContext:
        import zarr

        rest_grid, w_grid = _grid_from_geometry(params["rest_geom"]), _grid_from_geometry(params["w_geom"])
        rest_g = zarr.open_group(store=params["rest_path"], mode="r")
        w_g = zarr.open_group(store=params["weights_path"], mode="r")
        rest, body = rest_g["0"], rest_g["labels/body/0"] if params["body"] else None
        shared = rest_grid.shape == w_grid.shape and bool(np.allclose(rest_grid.to_phys, w_grid.to_phys, atol=1e-6))
        field = not params["scan"] and _needs_field(_blend_name(params["blend"]),
                                                    _WEIGHT_INTERPOLATIONS[params["winterp"]], params["coarse"])
        source = _TileSource(w_grid.shape, int(params["tile"]), w_g["indices"], w_g["weights"],
                             rest if shared else None, body if shared else None,
                             params["mats"].forward if field else None, one_hot=not params["scan"])
        return cls(params, _grid_from_geometry(params["out_geom"]), rest_grid, w_grid, source,
                   None if shared else rest, None if shared else body)


def _split_region(start: tuple[int, int, int], stop: tuple[int, int, int],
                  step: int) -> tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...] | None:
    """Two halves of an output region across its rows (z or y, the longer; cut at a multiple of
    ``step`` so that coarse cells are not cut), or None when neither axis spans two cells."""
    step = max(step, 1)
    extents = [b - a for a, b in zip(start, stop, strict=True)]
    for axis in sorted((0, 1), key=lambda a: -extents[a]):
        cut = start[axis] + (extents[axis] // 2 // step) * step
        if start[axis] < cut < stop[axis]:
            first_stop = tuple(cut if a == axis else stop[a] for a in range(3))
            second_start = tuple(cut if a == axis else start[a] for a in range(3))
            return (start, first_stop), (second_start, stop)  # type: ignore[return-value]
    return None


def _fill_halves(out: np.ndarray, status: np.ndarray, start: tuple[int, int, int], halves: Any,
                 region: Any) -> None:
    """Fill ``out`` and ``status`` (the region from voxel ``start``) with ``region(lo, hi)`` of each
    of its ``halves`` (:func:`_split_region`), one after the other."""
    for lo_, hi_ in halves:
        part = tuple(slice(a - s0, b - s0) for a, b, s0 in zip(lo_, hi_, start, strict=True))
        out[part], status[part] = region(lo_, hi_)


def _deform_region(context: _BlockContext, start: tuple[int, int, int],
                   stop: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Image and status of the output voxels [start, stop) of a chunked block (see
    :func:`_deform_block`)."""
    params = context.params
    out_grid, w_grid = context.out_grid, context.w_grid
    mats: _BoneMatrices = params["mats"]
    tile = params["segment"]
    far = [min(b, n - 1) for b, n in zip(stop, out_grid.shape, strict=True)]  # the next node
    corners = np.array([[x, y, z] for z in (start[0], far[0]) for y in (start[1], far[1])
                        for x in (start[2], far[2])], dtype=float)
    corners_phys = corners @ out_grid.to_phys[:3, :3].T + out_grid.to_phys[:3, 3]
    shape = tuple(b - a for a, b in zip(start, stop, strict=True))
    grow, passes = 1, 0
    wanted = np.zeros((0, 3), np.int64)  # tiles that misses asked for
    while True:
        pad = params["pad"] * grow
        tiles = _block_tiles(corners_phys, mats, params["lo"], params["hi"], params["presence"], w_grid,
                             tile, pad)
        if len(wanted):
            tiles = np.unique(np.concatenate([tiles, wanted]), axis=0)
        halves = (_split_region(start, stop, params["coarse"])
                  if len(tiles) > _TILES.capacity(context.source) else None)
        if not len(tiles) or halves is not None:
            out = np.full(shape, np.float32(params["default"]))
            status = np.zeros(shape, np.uint8)  # no bone can reach the region: no pre-image
            _fill_halves(out, status, start, halves or (), lambda lo_, hi_: _deform_region(context, lo_, hi_))
            break
        read = _TILES.acquire(params["run"], tiles, context.source)
        try:
            out, status, nodes_s, asked = _deform_tiles(context, start, stop, tiles, read)
        finally:
            _TILES.release(params["run"], tiles)
        everything = len(tiles) == int(np.prod(params["presence"].shape[:3]))
        if not (np.any(status == _MISS) or np.any(nodes_s == _MISS)) or everything:
            break
        if len(asked) and passes < _MAX_PASSES:  # read the tiles that the misses asked for
            wanted = np.concatenate([wanted, asked])
            passes += 1
            continue
        if grow >= _MAX_GROW:
            break
        grow *= 4  # misses that name no tile (the rest box off a shared grid): a wider margin
    return out, status


_SCAN_GROUP = 8  # voxels (at most) along each axis of the groups of cells whose reach is known
_SCAN_MARGIN = 8  # voxels read around a block's cells: how far the polish may step out of a cell


def _scan_group(tile: int, step: int) -> int:
    """Edge (voxels) of the scan's groups of cells: a multiple of ``step`` dividing the tile, up to
    ``_SCAN_GROUP`` (or one cell)."""
    per = tile // step
    cells = max((c for c in range(1, per + 1) if per % c == 0 and c * step <= _SCAN_GROUP), default=1)
    return cells * step


def _scan_reach(own: list[tuple[np.ndarray, np.ndarray]], tiles: tuple[int, ...], shape: tuple[int, ...],
                tile: int, step: int) -> tuple[int, np.ndarray, np.ndarray]:
    """The group edge and, per group of the weight grid's cells, the output-index box (x, y, z; lo
    and hi, each (GZ, GY, GX, 3); +inf / -inf where none) that its tetrahedra can cover, from the
    boxes of the lattice voxels of each weight tile's groups (``own``, :func:`_tile_reach` of the
    tiles in C order).

    Every corner of the scan's tetrahedra (the cells' corners and the fine cells' sub-cell
    corners) is a voxel on the lattice of the sub-cells' edge, mapped forward exactly, or an
    interpolation of such corners: the box of those voxels' images bounds the tetrahedra, for
    either blend.  A group's cells reach the first lattice voxels of the groups after it, whose
    boxes are joined to its own."""
    step = max(int(step), 1)
    group = _scan_group(tile, step)
    groups = tuple(int(g) for g in -(-np.asarray(shape) // group))
    lo = np.full((*groups, 3), np.inf)
    hi = np.full((*groups, 3), -np.inf)
    for t, (own_lo, own_hi) in zip(np.ndindex(*tiles), own, strict=True):
        where = tuple(slice(a * (tile // group), a * (tile // group) + m) for a, m in zip(t, own_lo.shape[:3],
                                                                                       strict=True))
        lo[where], hi[where] = own_lo, own_hi
    reach_lo, reach_hi = lo.copy(), hi.copy()
    for dz in range(2):
        for dy in range(2):
            for dx in range(2):
                part = (slice(0, groups[0] - dz), slice(0, groups[1] - dy), slice(0, groups[2] - dx))
                after = (slice(dz, None), slice(dy, None), slice(dx, None))
                reach_lo[part] = np.minimum(reach_lo[part], lo[after])
                reach_hi[part] = np.maximum(reach_hi[part], hi[after])
    return group, reach_lo, reach_hi


def _tile_reach(idx: np.ndarray, w: np.ndarray, a: np.ndarray, w_geom: Mapping[str, Any], out_geom: Mapping[str, Any],
                mats: _BoneMatrices, blend: int, step: int, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """The output-index boxes (lo, hi; (g, g, g, 3), x y z) of the lattice voxels that each group
    (:func:`_scan_group`) of the weight tile from voxel ``a`` (zyx; its indices ``idx`` and weights
    ``w``) holds, mapped forward exactly."""
    step = max(int(step), 1)
    group = _scan_group(tile, step)
    fine = max(step // _SCAN_SPLIT, 1)
    w_grid, out_grid = _grid_from_geometry(w_geom), _grid_from_geometry(out_geom)
    n = np.asarray(w_grid.shape)
    b = np.minimum(a + tile, n)
    pad = [(0, fine)] * 3 + [(0, 0)]  # the lattice call maps one node past the tile: edge values, dropped
    idx = np.pad(idx, pad, mode="edge")
    w = np.pad(w, pad, mode="edge")
    k = idx.shape[3]
    # tables over the whole grid into the tile's padded array (only the tile's voxels are read)
    full = [np.arange(int(m), dtype=np.int64) - int(o) for m, o in zip(n, a, strict=True)]
    layout = _Layout(np.zeros(3, np.int64), full[0] * (idx.shape[1] * idx.shape[2]), full[1] * idx.shape[2], full[2])
    # the lattice voxels min(j * fine, n - 1) in [a, b): j from first to last
    first = -(-a // fine)
    last = np.where(b >= n, -(-(n - 1) // fine), -(-b // fine) - 1)
    count = np.maximum(last - first, 1)
    images, _ = _lattice_serial((True, True, True), fine, n.astype(np.int64), w_grid.to_phys[:3].copy(), layout,
                                np.ascontiguousarray(idx.reshape(-1, k)), np.ascontiguousarray(w.reshape(-1, k)),
                                mats.forward, mats.dual_quat, int(blend), out_grid.to_index[:3].copy(),
                                first.astype(np.int64), np.ones(tuple(int(c) for c in count), np.uint8))
    keep = tuple(slice(0, int(m) + 1) for m in last - first)
    images = images[keep]
    voxel = [np.minimum(np.arange(f, f + m.stop) * fine, int(e) - 1) for f, m, e in zip(first, keep, n, strict=True)]
    # each group's box: the lattice voxels of a group are a run along each axis
    gid = [(v - a0) // group for v, a0 in zip(voxel, a, strict=True)]
    starts = [np.flatnonzero(np.r_[True, np.diff(g) > 0]) for g in gid]
    lo, hi = images, images
    for axis in range(3):
        lo = np.minimum.reduceat(lo, starts[axis], axis=axis)
        hi = np.maximum.reduceat(hi, starts[axis], axis=axis)
    return lo, hi


def _scan_region(context: _BlockContext, start: tuple[int, int, int],
                 stop: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Image and status of the output voxels [start, stop) of a chunked block by scan conversion.

    The block scan converts the cells of the groups that can reach it (:func:`_scan_reach`), with
    the cells around them (a cell's plan and fine corners look at its neighbours'), reading the
    weight tiles within ``_SCAN_MARGIN`` voxels of those cells (the polish may step out of a cell)
    through the tile pool; a block that needs more tiles than the pool holds is halved across its
    rows, as in :func:`_deform_block`.  Every index is the whole grids', so the result is the
    in-memory one bit for bit (but where a polish, or a bone's rigid pre-image in a fold, lies
    further than the margin from its cell: it then reads weights that are not there, or no rest
    value, and the voxel may take another pre-image or none)."""
    params = context.params
    shape = tuple(b - a for a, b in zip(start, stop, strict=True))
    s_xyz = np.asarray(start[::-1], float)
    e_xyz = np.asarray(stop[::-1], float) - 1.0
    need = np.all((params["reach_hi"] >= s_xyz - 1.0) & (params["reach_lo"] <= e_xyz + 1.0), axis=-1)
    out = np.full(shape, np.float32(params["default"]))
    status = np.zeros(shape, np.uint8)
    if not need.any():
        return out, status
    import scipy.ndimage as ndi

    step = max(int(params["coarse"]), 1)
    w_grid = context.w_grid
    counts = np.asarray(_scan_cell_counts(w_grid.shape, step))
    per_group = params["group"] // step
    groups = np.argwhere(need)
    g0, g1 = groups.min(axis=0), groups.max(axis=0) + 1
    c0 = np.maximum(g0 * per_group - 1, 0)  # one cell around the groups' cells
    c1 = np.minimum(g1 * per_group + 1, counts)
    scanned = need[g0[0]:g1[0], g0[1]:g1[1], g0[2]:g1[2]]
    for axis in range(3):
        scanned = np.repeat(scanned, per_group, axis=axis)
    scanned = np.pad(scanned, [(int(g * per_group - c), 1) for g, c in zip(g0, c0, strict=True)])
    scanned = scanned[:c1[0] - c0[0], :c1[1] - c0[1], :c1[2] - c0[2]]
    active = ndi.binary_dilation(scanned, structure=np.ones((3, 3, 3), bool))
    # the tiles within the margin of the active cells (each cell with its far corner)
    tile = context.source.tile
    n = np.asarray(w_grid.shape)
    r = -(-_SCAN_MARGIN // step) + 1
    near = np.argwhere(ndi.binary_dilation(np.pad(active, r), structure=np.ones((3, 3, 3), bool), iterations=r))
    near = near + c0 - r
    near = near[np.all((near >= 0) & (near < counts), axis=1)]
    tiles_at = np.zeros(tuple(-(-n // tile)), bool)
    for corner in (near * step, near * step + step):
        tiles_at[tuple((np.minimum(corner, n - 1) // tile).T)] = True
    tiles = np.argwhere(tiles_at)
    if len(tiles) > _TILES.capacity(context.source):
        halves = _split_region(start, stop, params["coarse"])
        if halves is not None:
            _fill_halves(out, status, start, halves, lambda lo_, hi_: _scan_region(context, lo_, hi_))
            return out, status
    read = _TILES.acquire(params["run"], tiles, context.source)
    try:
        rest_box = (near.min(axis=0) * step, np.minimum(near.max(axis=0) * step + step + 1, n))
        return _scan_tiles(context, start, stop, c0, active, scanned, rest_box, read)
    finally:
        _TILES.release(params["run"], tiles)


def _scan_tiles(context: _BlockContext, start: tuple[int, int, int], stop: tuple[int, int, int], c0: np.ndarray,
                active: np.ndarray, scanned: np.ndarray, rest_box: tuple[np.ndarray, np.ndarray],
                read: _TileArrays) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_scan_region`'s scan conversion of the ``scanned`` cells of the box of cells from
    ``c0`` (zyx; ``active`` around them) once their tiles are read (``read``): the weights, and the rest
    image and body mask on a shared grid, where they lie in the tile pool; off a shared grid the
    rest box under ``rest_box`` (voxel start and stop of the weight grid) is read."""
    params = context.params
    w_grid, rest_grid = context.w_grid, context.rest_grid
    weights = _ScanWeights(w_grid, read.layout, read.idx, read.w)
    if read.rest is not None:  # the rest image (and body mask) of the tiles, where they lie in the pool
        rest = _ScanRest(rest_grid, read.layout, read.rest, read.body, True, False)
    else:  # the rest box under the cells' box
        r0, r1 = _rest_region(rest_grid, w_grid, rest_box[0], rest_box[1], params["pad"])
        region = tuple(slice(int(a), int(b)) for a, b in zip(r0, r1, strict=True))
        image = np.ascontiguousarray(context.rest[region], dtype=np.float32)
        body = (np.ascontiguousarray(context.body[region], dtype=np.uint8).reshape(-1) if context.body is not None
                else np.zeros(0, np.uint8))
        rest = _ScanRest(rest_grid, _dense_layout(image.shape, r0), image.reshape(-1), body, False, True)
    shape = tuple(b - a for a, b in zip(start, stop, strict=True))
    out, status, _ = _scan_box(weights, rest, params["mats"], context.out_grid, c0.astype(np.int64),
                               active.astype(np.uint8), scanned, out_start=np.asarray(start, np.int64),
                               out_shape=shape, parallel=False, blend=_blend_name(params["blend"]),
                               iterations=params["iterations"], tolerance=params["tolerance"],
                               max_residual=params["max_residual"], default=params["default"], nearest_sample=False,
                               step=max(int(params["coarse"]), 1), keep_pre=False,
                               bone_priority=params["bone_priority"])
    return out, status


def _deform_tiles(context: _BlockContext, start: tuple[int, int, int], stop: tuple[int, int, int],
                  tiles: np.ndarray, read: _TileArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the kernel over the output voxels [start, stop) on the block's ``tiles`` (zyx tile
    indices), acquired as ``read``: image, status, the coarse nodes' status and the tiles (zyx
    tile indices, (N, 3)) whose absence made misses."""
    params = context.params
    out_grid, rest_grid, w_grid = context.out_grid, context.rest_grid, context.w_grid
    mats: _BoneMatrices = params["mats"]
    shape = tuple(b - a for a, b in zip(start, stop, strict=True))
    out = np.full(shape, np.float32(params["default"]))
    status = np.zeros(shape, np.uint8)
    if read.rest is not None:  # the rest image read tile by tile with the weights
        rest, body, rlay = read.rest, read.body, read.layout
    else:  # the rest box under the block's tiles' bounding box
        w_start = tiles.min(axis=0) * context.source.tile
        w_stop = np.minimum((tiles.max(axis=0) + 1) * context.source.tile, w_grid.shape)
        rs, re_ = _rest_region(rest_grid, w_grid, w_start, w_stop, params["pad"])
        region = tuple(slice(int(a), int(b)) for a, b in zip(rs, re_, strict=True))
        rest_box = np.ascontiguousarray(context.rest[region], dtype=np.float32)
        rest, rlay = rest_box.reshape(-1), _dense_layout(rest_box.shape, rs)
        body = (np.ascontiguousarray(context.body[region], dtype=np.uint8).reshape(-1)
                if context.body is not None else np.zeros(0, np.uint8))
    nodes_x, nodes_s, cells, koff = _coarse_arrays(start, stop, out_grid.shape, params["coarse"])
    residual = np.empty(shape, np.float32)
    tile = context.source.tile
    wanted = np.zeros(read.onehot.shape[0] // tile ** 3, np.uint8)
    _run_serial(
        out, status, residual, np.asarray(start, np.int64),
        np.asarray(out_grid.shape, np.int64), out_grid.to_phys[:3].copy(),
        np.ascontiguousarray(out_grid.to_index[:3, :3]), _read_only(rest), body, rlay,
        np.asarray(rest_grid.shape, np.int64), rest_grid.to_index[:3].copy(), read.idx, read.w, read.onehot,
        wanted, read.field, read.layout, np.asarray(w_grid.shape, np.int64), w_grid.to_index[:3].copy(),
        mats.forward, mats.inverse, mats.dual_quat, params["lo"], params["hi"], params["presence"],
        params["segment"], params["rigid_lo"], params["rigid_hi"], params["blend"], params["winterp"], False,
        params["iterations"], params["tolerance"], params["max_residual"], params["default"],
        params["segment"], max(params["coarse"], 1), nodes_x, nodes_s, cells, koff, False,
    )
    return out, status, nodes_s, _flagged_tiles(wanted, read.layout, tile)
