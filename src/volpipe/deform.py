"""Volume skeletal-subspace deformation (SSD) by backward mapping (Rhee et al. 2007, section 5).

Every rest (base-pose) point ``x`` carries skinning weights ``w_j(x)`` of bone transforms ``T_j``
(4x4, base -> pose, LPS mm).  Its posed position is ``M(x) x`` with the blended transform

* ``blend="linear"`` (the paper): ``M(x) = sum_j w_j(x) T_j``;
* ``blend="dq"``: the rigid transform of the normalised dual quaternion ``sum_j w_j(x) q_j``.

The weights at ``x`` are trilinear interpolations of the per-voxel (bone, weight) pairs of the
weight store (``weight_interpolation="nearest"`` picks the nearest voxel's).  Bone voxels carry
one-hot weights, so bone moves exactly rigidly; soft tissue follows the blended transform.

Backward mapping: for every output voxel ``y`` (a physical point of the output grid) the kernel
solves ``M(x) x = y`` by the skinning-aware fixed point ``x <- M(x)^-1 y``.  Solving every voxel
is the expensive part, so the output grid is covered by coarse cells of ``coarse`` voxels:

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
   bone ``b`` whose rigid pre-image ``T_b^-1 y`` lies in a trilinear cell of ``b``'s one-hot
   voxels takes that pre-image.  One whose rigid pre-image lies in a cell with only some corners
   in ``b`` (the bone's surface layer, most of a small bone) is solved from ``T_b^-1 y`` first,
   and takes that pre-image when the fixed point converges there.

The rest volume is then sampled trilinearly at ``x`` (through the rest image's own origin, spacing
and direction).  Output voxels whose best residual exceeds ``max_residual`` voxels, or whose
pre-image lies outside the rest grid, get no pre-image: they are 0 in ``valid`` and hold
``default`` in the image.

The kernels are numba (``parallel=True`` over rows in memory; one block per dask task in
the chunked path, where :func:`deform_chunked` maps :func:`_deform_block` over the output chunks,
each block reading only the bounding box of its candidate pre-images from the zarr stores).
"""

from __future__ import annotations

import json
import math
import mmap
import os
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numba
import numpy as np
import SimpleITK as sitk
from numba import njit, prange

from volpipe.io import SPACE, InputError, atomic_path, image_geometry, write_image
from volpipe.spatial import index_to_physical_matrix

if TYPE_CHECKING:  # pragma: no cover
    from volpipe.weights import VoxelWeights

__all__ = [
    "BLENDS",
    "Deformed",
    "deform_volume",
    "deform_chunked",
    "deform_labels",
    "piecewise_rigid",
    "piecewise_rigid_labels",
    "write_volume_zarr",
    "read_volume_zarr",
]

BLENDS = ("linear", "dq")
_WEIGHT_INTERPOLATIONS = ("linear", "nearest")
# one-hot map values: bone b + 1 where a voxel's weights are one-hot of bone b; 0 for voxels in
# tiles of a block's region that were not read (so that an unread tile is a page of zeros that
# is never touched), 255 where the weights are not one-hot
_NOT_LOADED = 0
_NOT_ONE_HOT = 255
_MAX_BONES = 254
_PARALLEL_CHUNK = 8  # rows per dynamically scheduled parallel chunk
_ONE_HOT_EPS = 1e-6
_EXACT = 1e-9  # residual (voxels) of an exact rigid pre-image
_WANDER = 2.0  # residual (output voxels) under which a step out of the loaded weights is a miss
_MAX_GROW = 16  # largest growth of a chunked block's margin (pad * _MAX_GROW voxels)
# tiles a chunked block may read before it is computed in halves (6.5 MB each with 4 weights and a body mask)
_BLOCK_TILE_BUDGET = 64
# resident bytes (_resident_bytes) that the chunked blocks running in one process may hold at once
_PROCESS_MEMORY_BUDGET = 768 * 2**20
# decoded tiles that one process keeps for the chunked blocks that follow (_TileCache)
_TILE_CACHE_BYTES = 512 * 2**20
_STALL = 0.9  # a fixed-point start is dropped when its residual shrinks by less than this factor
_CELL_FACTOR = 3.0  # a coarse cell is interpolated when its probes' residuals are below this * tolerance
_MIXED_STARTS = 1  # starts (the nearest valid nodes' pre-images) per voxel of a mixed coarse cell
# the piecewise-rigid baseline (piecewise_rigid and piecewise_rigid_labels): the hard weights read at
# the nearest voxel, no blending, every voxel solved from its bones' starts (no coarse nodes)
_PIECEWISE_OPTIONS = dict(blend="linear", iterations=2, tolerance=1e-6, weight_interpolation="nearest", segment=64,
                          coarse=0, want_residual=False)
# kernel status codes
_INVALID, _VALID, _MISS = 0, 1, 2
# coarse cell classes (see _cell_row)
_CELL_EMPTY, _CELL_INTERPOLATE, _CELL_SOLVE, _CELL_MIXED = 0, 1, 2, 3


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
    """

    image: sitk.Image
    valid: sitk.Image
    residual_vox: np.ndarray | None = None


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

    Returns
    -------
    Deformed
        Image (float32) and valid mask on the output grid.

    Raises
    ------
    InputError
        If a bone lacks a transform, a transform is not a finite 4x4 matrix, or an option is bad.
    """
    out = reference if reference is not None else rest
    rest_arr = sitk.GetArrayViewFromImage(rest).astype(np.float32, copy=False)
    image, status, residual = _deform_array(
        rest_arr, _grid_of(rest), weights, transforms, _grid_of(out),
        blend=blend, iterations=iterations, tolerance=tolerance, max_residual=max_residual,
        default=default, weight_interpolation=weight_interpolation, nearest_sample=False,
        segment=segment, coarse=coarse, want_residual=return_residual,
        bone_priority=bone_priority, body=_body_array(body, rest),
    )
    return Deformed(
        image=_image_like(image, out),
        valid=_image_like(status, out),
        residual_vox=residual if return_residual else None,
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
) -> sitk.Image:
    """Move a label map through the same backward mapping.

    Parameters
    ----------
    labels : SimpleITK.Image
        Integer label map on the rest grid (values below 2**24).
    weights, transforms, reference, blend, iterations, tolerance, max_residual, segment, coarse, bone_priority, body
        As :func:`deform_volume` (the same ``body`` gives the same pre-images as the volume's).
    interpolation : {"linear", "nearest"}
        ``"linear"``: every output voxel takes the label with the largest trilinear weight
        among the 8 rest voxels around its pre-image (a label boundary moves by fractions of a
        voxel, as a smooth surface would); ``"nearest"``: the nearest rest voxel's label.

    Returns
    -------
    SimpleITK.Image
        Label map of ``labels``' pixel type on the output grid; 0 where no pre-image was found.
    """
    arr = _check_labels(labels)
    options = dict(blend=blend, iterations=iterations, tolerance=tolerance, max_residual=max_residual,
                   segment=segment, coarse=coarse, bone_priority=bone_priority, body=_body_array(body, labels))

    def move(values: np.ndarray, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        image, status, _ = _deform_array(
            values, _grid_of(labels), weights, transforms, _grid_of(reference if reference is not None else labels),
            default=0.0, weight_interpolation="linear", nearest_sample=nearest, want_residual=False,
            **options)
        return image, status

    return _move_labels(labels, arr, move, reference, interpolation)


def piecewise_rigid_labels(
    labels: sitk.Image,
    labels_or_weights: sitk.Image | VoxelWeights,
    transforms: Mapping[str, np.ndarray],
    *,
    reference: sitk.Image | None = None,
    bone_labels: Mapping[str, int] | None = None,
    interpolation: str = "linear",
) -> sitk.Image:
    """Move a label map with the piecewise-rigid baseline (:func:`piecewise_rigid`).

    ``interpolation`` as :func:`deform_labels`, so that the baseline and the SSD are compared
    with the same label resampling.
    """
    arr = _check_labels(labels)
    hard = _hard_assignment(labels_or_weights, labels, bone_labels)

    def move(values: np.ndarray, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        image, status, _ = _deform_array(
            values, _grid_of(labels), hard, transforms, _grid_of(reference if reference is not None else labels),
            max_residual=0.5, default=0.0, nearest_sample=nearest, **_PIECEWISE_OPTIONS)
        return image, status

    return _move_labels(labels, arr, move, reference, interpolation)


def _check_labels(labels: sitk.Image) -> np.ndarray:
    arr = sitk.GetArrayViewFromImage(labels)
    if arr.dtype.kind == "f" or (arr.size and int(np.max(arr)) >= 2**24):
        raise InputError("deform_labels: labels must be an integer image with values below 2**24")
    return arr


def _body_array(body: sitk.Image | None, rest: sitk.Image) -> np.ndarray | None:
    """The body mask as a uint8 array on the rest grid (checked), or None."""
    if body is None:
        return None
    if tuple(body.GetSize()) != tuple(rest.GetSize()) or not np.allclose(
            index_to_physical_matrix(body), index_to_physical_matrix(rest), atol=1e-4):
        raise InputError(f"deform: the body mask (size {body.GetSize()}) is not on the rest grid "
                         f"(size {rest.GetSize()}, same spacing, origin and direction needed)")
    return np.ascontiguousarray(sitk.GetArrayViewFromImage(body) != 0, dtype=np.uint8)


def _move_labels(labels: sitk.Image, arr: np.ndarray, move: Any, reference: sitk.Image | None,
                 interpolation: str) -> sitk.Image:
    """Labels on the output grid: nearest rest voxel, or the trilinear-weight vote of the 8 rest
    voxels around each pre-image (read back by moving the rest index coordinates, which
    trilinear sampling reproduces exactly)."""
    out = reference if reference is not None else labels
    if interpolation not in ("linear", "nearest"):
        raise InputError(f"deform_labels: interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    if interpolation == "nearest":
        image, _ = move(arr.astype(np.float32), True)
        return _image_like(image.astype(arr.dtype), out)
    index = np.meshgrid(*[np.arange(n, dtype=np.float32) for n in arr.shape], indexing="ij")  # z, y, x
    pre = []
    status = None
    for coordinate in index:
        moved, status = move(coordinate, False)
        pre.append(moved)
    valid = status == _VALID
    u = np.stack([p[valid] for p in pre]).astype(np.float64)  # (3, N) z, y, x
    shape = np.asarray(arr.shape)[:, None]
    u = np.clip(u, 0.0, shape - 1.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), np.maximum(shape - 2, 0))
    f = u - i0
    corner_labels = np.empty((8, u.shape[1]), arr.dtype)
    corner_weights = np.empty((8, u.shape[1]))
    for c in range(8):
        d = np.array([(c >> 2) & 1, (c >> 1) & 1, c & 1])[:, None]
        j = np.minimum(i0 + d, shape - 1)
        corner_labels[c] = arr[j[0], j[1], j[2]]
        corner_weights[c] = np.prod(np.where(d == 1, f, 1.0 - f), axis=0)
    score = np.zeros((8, u.shape[1]))
    for c in range(8):
        score[c] = np.sum(corner_weights * (corner_labels == corner_labels[c]), axis=0)
    best = np.argmax(score, axis=0)
    result = np.zeros(valid.shape, arr.dtype)
    result[valid] = corner_labels[best, np.arange(u.shape[1])]
    return _image_like(result, out)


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

    Returns
    -------
    Deformed
        Where two bones' material lands on the same output voxel, the first pre-image found
        wins; output voxels reached by no bone are invalid.
    """
    hard = _hard_assignment(labels_or_weights, rest, bone_labels)
    out = reference if reference is not None else rest
    rest_arr = sitk.GetArrayViewFromImage(rest).astype(np.float32, copy=False)
    image, status, _ = _deform_array(
        rest_arr, _grid_of(rest), hard, transforms, _grid_of(out), max_residual=max_residual,
        default=default, nearest_sample=bool(nearest_sample), **_PIECEWISE_OPTIONS)
    return Deformed(image=_image_like(image, out), valid=_image_like(status, out))


def deform_chunked(
    rest_zarr: str | os.PathLike[str],
    weights_zarr: str | os.PathLike[str],
    transforms: Mapping[str, np.ndarray],
    out_zarr: str | os.PathLike[str],
    *,
    chunks: int = 64,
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
    nifti: str | os.PathLike[str] | None = None,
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
    chunks : int
        Edge of the output chunks, which are also the dask blocks and the warm-start segments.
    scheduler : distributed.Client or str, optional
        A dask distributed client (or its address); the threaded scheduler by default.
    reference : SimpleITK.Image or geometry dict, optional
        Output grid; the rest grid by default.
    blend, iterations, tolerance, max_residual, default, weight_interpolation, coarse, bone_priority
        As :func:`deform_volume` (``chunks`` must be a multiple of ``coarse``); with the same
        options and ``segment=chunks`` the two agree voxel for voxel.
    pad : int
        Voxels added around each block's input region.
    nifti : path-like, optional
        Also write the deformed image as NIfTI (reads the whole output into memory).

    Returns
    -------
    pathlib.Path
        ``out_zarr``.
    """
    import dask.array as da
    import zarr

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
    has_body = "labels/body/0" in rest_group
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
    lo, hi, olo, ohi, presence = _influence_boxes_zarr(weights_group, len(bones), chunks, weights_p)
    out_grid = _grid_from_geometry(out_geom)
    if bone_priority:
        rigid_lo, rigid_hi = _rigid_boxes(olo, ohi, mats, _grid_from_geometry(w_geom), out_grid)
    else:
        rigid_lo, rigid_hi = _empty_boxes(len(bones))

    out_shape = tuple(int(n) for n in out_geom["size"][::-1])
    params = dict(
        rest_path=str(rest_p), weights_path=str(weights_p), rest_geom=rest_geom, w_geom=w_geom,
        out_geom=out_geom, mats=mats, lo=lo, hi=hi, presence=presence, rigid_lo=rigid_lo, rigid_hi=rigid_hi,
        blend=BLENDS.index(blend),
        winterp=_WEIGHT_INTERPOLATIONS.index(weight_interpolation), iterations=int(iterations),
        tolerance=float(tolerance), max_residual=float(max_residual), default=float(default),
        segment=int(chunks), pad=int(pad), coarse=int(coarse), body=has_body, run=uuid.uuid4().hex,
    )
    out_p = Path(out_zarr)
    with atomic_path(out_p, directory=True) as tmp:
        group = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        z_img = group.create_array("0", shape=out_shape, dtype=np.float32,
                                   chunks=(chunks,) * 3, fill_value=float(default))
        labels = group.create_group("labels")
        labels.create_group("valid").create_array(
            "0", shape=out_shape, dtype=np.uint8, chunks=(chunks,) * 3, fill_value=0)
        # each task deforms one output chunk and writes it to both arrays (whole chunks: no
        # lock), returning only its count of valid voxels, so that no block waits in memory
        template = da.zeros(out_shape, chunks=(chunks,) * 3, dtype=np.float32)
        counts = da.map_blocks(partial(_deform_and_store, params=params, out_path=str(tmp)), template,
                               chunks=tuple((1,) * len(c) for c in template.chunks), dtype=np.int64,
                               meta=np.empty((0, 0, 0), np.int64))
        try:
            if scheduler is None:
                import dask

                dask.compute(counts, scheduler="threads")
            else:
                client = scheduler
                if isinstance(scheduler, str):
                    from distributed import Client

                    client = Client(scheduler)
                client.compute(counts, sync=True)
        finally:
            _TILES.forget(params["run"])
        _write_ome_attrs(group, out_geom, name="deformed")
        _write_ome_attrs(labels["valid"], out_geom, name="valid", label=True)
        labels.attrs["ome"] = {"version": "0.5", "labels": ["valid"]}
        if nifti is not None:
            write_image(_image_from_geometry(np.asarray(z_img[...]), out_geom), nifti)
    return out_p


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
    return _Layout(np.asarray(offset, np.int64), np.arange(nz, dtype=np.int64) * (ny * nx),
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

    return _Layout(np.asarray(offset, np.int64), axis(extent[0], nt[1] * nt[2] * cube, tile * tile),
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


def _check_options(blend: str, weight_interpolation: str, iterations: int, tolerance: float,
                   max_residual: float, segment: int, coarse: int) -> None:
    if isinstance(coarse, bool) or not isinstance(coarse, int) or coarse < 0:
        raise InputError(f"deform: coarse must be a non-negative integer, got {coarse!r}")
    if coarse > 1 and segment % coarse:
        raise InputError(f"deform: the chunk/segment length {segment} must be a multiple of coarse={coarse}")
    if blend not in BLENDS:
        raise InputError(f"deform: blend must be one of {list(BLENDS)}, got {blend!r}")
    if weight_interpolation not in _WEIGHT_INTERPOLATIONS:
        raise InputError(f"deform: weight_interpolation must be one of {list(_WEIGHT_INTERPOLATIONS)}, "
                         f"got {weight_interpolation!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise InputError(f"deform: iterations must be a positive integer, got {iterations!r}")
    if isinstance(segment, bool) or not isinstance(segment, int) or segment < 1:
        raise InputError(f"deform: segment/chunks must be a positive integer, got {segment!r}")
    if not (tolerance > 0 and max_residual >= tolerance):
        raise InputError(f"deform: need 0 < tolerance <= max_residual, got {tolerance!r}, {max_residual!r}")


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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-memory driver shared by the public functions: (image, status uint8, residual)."""
    _check_options(blend, weight_interpolation, iterations, tolerance, max_residual, segment, coarse)
    idx, w = _check_weight_arrays(weights)
    mats = _bone_matrices(list(weights.bones), transforms, "skinning weights")
    w_grid = _grid_from_geometry(weights.geometry)
    onehot = _one_hot_map(idx, w)
    k = idx.shape[3]
    field = _field_for(idx.reshape(-1, k), w.reshape(-1, k), mats, blend, weight_interpolation, coarse,
                       (slice(None),))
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
    rest_flat = np.ascontiguousarray(rest_arr, dtype=np.float32).reshape(-1)
    body_flat = np.zeros(0, np.uint8) if body is None else np.ascontiguousarray(body, dtype=np.uint8).reshape(-1)
    nodes_x, nodes_s, cells, koff = _coarse_arrays((0, 0, 0), out_grid.shape, out_grid.shape, coarse)
    # dynamic scheduling: the cost of a row differs a lot (bone, blended tissue, no pre-image)
    previous_chunksize = numba.set_parallel_chunksize(_PARALLEL_CHUNK)
    try:
        _run_parallel(
            out, status, residual, zero3, np.asarray(out_grid.shape, np.int64), out_grid.to_phys[:3],
            np.ascontiguousarray(out_grid.to_index[:3, :3]), rest_flat, body_flat,
            _dense_layout(rest_arr.shape), np.asarray(rest_grid.shape, np.int64), rest_grid.to_index[:3].copy(),
            idx.reshape(-1, k), w.reshape(-1, k), onehot.reshape(-1), field,
            _dense_layout(idx.shape), np.asarray(w_grid.shape, np.int64), w_grid.to_index[:3].copy(),
            mats.forward, mats.inverse, mats.dual_quat, lo, hi, presence, int(segment), rigid_lo, rigid_hi,
            BLENDS.index(blend), _WEIGHT_INTERPOLATIONS.index(weight_interpolation),
            bool(nearest_sample), int(iterations), float(tolerance), float(max_residual),
            float(default), int(segment), int(max(coarse, 1)), nodes_x, nodes_s, cells, koff,
            bool(want_residual),
        )
    finally:
        numba.set_parallel_chunksize(previous_chunksize)
    return out, status, residual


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


def _empty_boxes(nbones: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-bone (lo, hi) index boxes that hold nothing yet (lo > hi), to be grown."""
    return (np.full((nbones, 3), np.iinfo(np.int64).max, np.int64), np.full((nbones, 3), -1, np.int64))


def _rigid_boxes(one_hot_lo: np.ndarray, one_hot_hi: np.ndarray, mats: _BoneMatrices, w_grid: _Grid,
                 out_grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Output-grid index boxes (zyx, inclusive) of each bone's posed one-hot voxels.

    An output voxel in bone b's box is a candidate for bone priority: where the blended mapping
    folds (a finger flexed against the palm) an output voxel can have several pre-images, and the
    one in a posed bone wins (bone is solid), namely ``T_b^-1 y`` when it falls in a trilinear
    cell of b's one-hot voxels, where the blend is exactly ``T_b``.
    """
    rigid_lo, rigid_hi = _empty_boxes(one_hot_lo.shape[0])
    for b in range(one_hot_lo.shape[0]):
        if one_hot_hi[b, 0] < 0:
            continue
        lo_, hi_ = one_hot_lo[b] - 1, one_hot_hi[b] + 1
        corners = np.array([[x, y, z, 1.0] for z in (lo_[0], hi_[0]) for y in (lo_[1], hi_[1])
                            for x in (lo_[2], hi_[2])])
        fwd = np.vstack([mats.forward[b], [0, 0, 0, 1]])
        posed = (out_grid.to_index @ fwd @ w_grid.to_phys @ corners.T)[:3].T  # output (x, y, z)
        rigid_lo[b] = np.floor(posed.min(axis=0)).astype(np.int64)[::-1]
        rigid_hi[b] = np.ceil(posed.max(axis=0)).astype(np.int64)[::-1]
    return rigid_lo, rigid_hi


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


def _field_for(idx: np.ndarray, w: np.ndarray, mats: _BoneMatrices, blend: str,
               weight_interpolation: str, coarse: int, parts: tuple[slice, ...]) -> np.ndarray:
    """Per-voxel blend matrices (flat, (N, 12)) of the flat (N, k) weights for trilinear linear
    blending without coarse nodes (where most voxels evaluate the blend, so that the field pays),
    filled over the element ranges ``parts`` (the tiles read); an empty (0, 12) array otherwise."""
    if blend == "linear" and weight_interpolation == "linear" and coarse <= 1 and idx.size:
        k = idx.shape[1]
        field = np.zeros((idx.shape[0], 12), np.float32)
        for part in parts:
            field[part] = _matrix_field(idx[part].reshape(-1, 1, 1, k), w[part].reshape(-1, 1, 1, k),
                                        mats.forward).reshape(-1, 12)
        return field
    return np.zeros((0, 12), np.float32)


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


def _hard_assignment(labels_or_weights: Any, rest: sitk.Image, bone_labels: Mapping[str, int] | None) -> Any:
    """One-hot weights (K=1) of the nearest bone (label map) or the largest weight (weights)."""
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
        geometry = image_geometry(labels_or_weights)
    else:
        idx, w = _check_weight_arrays(labels_or_weights)
        bones = list(labels_or_weights.bones)
        nearest = np.take_along_axis(idx, np.argmax(w, axis=-1)[..., None], axis=-1)[..., 0]
        geometry = labels_or_weights.geometry
    return _HardWeights(
        indices=nearest.astype(np.uint8)[..., None],
        weights=np.ones((*nearest.shape, 1), np.float32),
        bones=bones,
        geometry=geometry,
    )


@dataclass(frozen=True)
class _HardWeights:
    indices: np.ndarray
    weights: np.ndarray
    bones: list[str]
    geometry: dict


# ============================================================================ numba kernels
@njit(parallel=True, fastmath=False, cache=True)
def _one_hot_map(idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Bone + 1 of every voxel whose weights are one-hot, 255 elsewhere; shape (Z, Y, X) uint8."""
    nz, ny, nx, k = idx.shape
    out = np.empty((nz, ny, nx), np.uint8)
    for z in prange(nz):
        for y in range(ny):
            for x in range(nx):
                best = 0
                for s in range(1, k):
                    if w[z, y, x, s] > w[z, y, x, best]:
                        best = s
                rest = 0.0
                for s in range(k):
                    if s != best:
                        rest += w[z, y, x, s]
                if w[z, y, x, best] >= 1.0 - _ONE_HOT_EPS and rest <= _ONE_HOT_EPS:
                    out[z, y, x] = idx[z, y, x, best] + 1
                else:
                    out[z, y, x] = _NOT_ONE_HOT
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


def _influence_boxes_zarr(group: Any, nbones: int, block: int,
                          where: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_influence_boxes` of a weights store, tile by tile (memory bounded by one tile of
    ``block`` voxels whatever the volume's size): boxes, the boxes of each bone's one-hot voxels
    (zyx, inclusive), and the presence map."""
    zi, zw = group["indices"], group["weights"]
    shape = tuple(int(n) for n in zi.shape[:3])
    lo, hi = _empty_boxes(nbones)
    olo, ohi = _empty_boxes(nbones)
    presence = np.zeros((*(-(-n // block) for n in shape), nbones), np.bool_)
    for z0 in range(0, shape[0], block):
        for y0 in range(0, shape[1], block):
            for x0 in range(0, shape[2], block):
                where_ = (slice(z0, z0 + block), slice(y0, y0 + block), slice(x0, x0 + block))
                idx = np.asarray(zi[where_])
                if idx.size and int(idx.max()) >= nbones:
                    raise InputError(f"weights store {where}: bone index {int(idx.max())} out of range "
                                     f"for {nbones} bones")
                w = np.asarray(zw[where_], dtype=np.float32)
                offset = np.array([z0, y0, x0], np.int64)
                pres = _presence(idx, w, nbones, block)
                presence[z0 // block, y0 // block, x0 // block] |= pres[0, 0, 0]
                _boxes_from_presence(pres, offset, shape, block, lo, hi)
                _grow_one_hot_boxes(_one_hot_map(idx, w), offset, olo, ohi)
    return lo, hi, olo, ohi, presence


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
    ix0 -= wlay.offset[2]
    iy0 -= wlay.offset[1]
    iz0 -= wlay.offset[0]
    ix1 -= wlay.offset[2]
    iy1 -= wlay.offset[1]
    iz1 -= wlay.offset[0]
    if (ix0 < 0 or iy0 < 0 or iz0 < 0 or ix1 >= wlay.x.shape[0] or iy1 >= wlay.y.shape[0]
            or iz1 >= wlay.z.shape[0]):
        return False, 0, 0, 0, 0, 0, 0, fx, fy, fz
    return (True, wlay.x[ix0], wlay.y[iy0], wlay.z[iz0], wlay.x[ix1], wlay.y[iy1], wlay.z[iz1],
            fx, fy, fz)


@njit(fastmath=False, cache=True, inline="always")
def _unloaded(onehot, ix0, iy0, iz0, ix1, iy1, iz1):
    """Whether a corner of the cell (element offsets of :func:`_weight_cell`) lies in a tile of
    the region that was not read."""
    return (onehot[iz0 + iy0 + ix0] == _NOT_LOADED or onehot[iz0 + iy0 + ix1] == _NOT_LOADED
            or onehot[iz0 + iy1 + ix0] == _NOT_LOADED or onehot[iz0 + iy1 + ix1] == _NOT_LOADED
            or onehot[iz1 + iy0 + ix0] == _NOT_LOADED or onehot[iz1 + iy0 + ix1] == _NOT_LOADED
            or onehot[iz1 + iy1 + ix0] == _NOT_LOADED or onehot[iz1 + iy1 + ix1] == _NOT_LOADED)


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
    a blended transform, -2 when the weights needed lie outside the loaded region.
    """
    inside, ix0, iy0, iz0, ix1, iy1, iz1, fx, fy, fz = _weight_cell(x0, x1, x2, wpi, wfull, wlay, winterp)
    if not inside or _unloaded(onehot, ix0, iy0, iz0, ix1, iy1, iz1):
        return -2
    b = _uniform_bone(onehot, ix0, iy0, iz0, ix1, iy1, iz1)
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
    total = 0.0
    for t in range(nt):
        total += acc[touched[t]]
    if nt == 0 or total <= 0.0:
        bb = widx[iz0 + iy0 + ix0, 0]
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
    r0 = m[0] * x0 + m[1] * x1 + m[2] * x2 + m[3] - y0
    r1 = m[4] * x0 + m[5] * x1 + m[6] * x2 + m[7] - y1
    r2 = m[8] * x0 + m[9] * x1 + m[10] * x2 + m[11] - y2
    v0 = pout[0, 0] * r0 + pout[0, 1] * r1 + pout[0, 2] * r2
    v1 = pout[1, 0] * r0 + pout[1, 1] * r1 + pout[1, 2] * r2
    v2 = pout[2, 0] * r0 + pout[2, 1] * r1 + pout[2, 2] * r2
    return math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)


@njit(fastmath=False, cache=True, inline="always")
def _affine(a, x0, x1, x2):
    """The first 3 rows of affine matrix ``a`` applied to (x0, x1, x2)."""
    return (a[0, 0] * x0 + a[0, 1] * x1 + a[0, 2] * x2 + a[0, 3],
            a[1, 0] * x0 + a[1, 1] * x1 + a[1, 2] * x2 + a[1, 3],
            a[2, 0] * x0 + a[2, 1] * x1 + a[2, 2] * x2 + a[2, 3])


@njit(fastmath=False, cache=True, inline="always")
def _solve(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot,
           field, fwd, dq, blend, winterp, acc, touched, m):
    """Fixed point x <- M(x)^-1 y from x; best point into xb. Returns (residual_vox, miss).

    ``miss``: the weights needed were not loaded, at the start or within ``_WANDER`` output
    voxels of a pre-image.
    """
    best = np.inf
    last = np.inf
    for it in range(iterations + 1):
        code = _eval_blend(x[0], x[1], x[2], wpi, wfull, wlay, widx, wval, onehot, field, fwd,
                           dq, blend, winterp, acc, touched, m)
        if code == -2:  # the weights there were not read (a block of the chunked path)
            # the start itself, or a step from near convergence: the block needs more of the
            # stores; a step of a start that is far from converging just ends that start
            return best, it == 0 or last <= _WANDER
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


@njit(fastmath=False, cache=True, inline="always")
def _sample(rest, rlay, rfull, rpi, x0, x1, x2, nearest, default):
    """Rest value at physical x: (value, inside, miss)."""
    nz, ny, nx = rfull[0], rfull[1], rfull[2]
    ux, uy, uz = _affine(rpi, x0, x1, x2)
    if ux < -0.5 or uy < -0.5 or uz < -0.5 or ux > nx - 0.5 or uy > ny - 0.5 or uz > nz - 0.5:
        return default, False, False
    ux = min(max(ux, 0.0), nx - 1.0)
    uy = min(max(uy, 0.0), ny - 1.0)
    uz = min(max(uz, 0.0), nz - 1.0)
    sz, sy, sx = rlay.z.shape[0], rlay.y.shape[0], rlay.x.shape[0]
    if nearest:
        ix = int(math.floor(ux + 0.5)) - rlay.offset[2]
        iy = int(math.floor(uy + 0.5)) - rlay.offset[1]
        iz = int(math.floor(uz + 0.5)) - rlay.offset[0]
        if ix < 0 or iy < 0 or iz < 0 or ix >= sx or iy >= sy or iz >= sz:
            return default, True, True
        return rest[rlay.z[iz] + rlay.y[iy] + rlay.x[ix]], True, False
    ix0 = min(int(math.floor(ux)), max(nx - 2, 0))
    iy0 = min(int(math.floor(uy)), max(ny - 2, 0))
    iz0 = min(int(math.floor(uz)), max(nz - 2, 0))
    fx, fy, fz = ux - ix0, uy - iy0, uz - iz0
    ix1 = min(ix0 + 1, nx - 1) - rlay.offset[2]
    iy1 = min(iy0 + 1, ny - 1) - rlay.offset[1]
    iz1 = min(iz0 + 1, nz - 1) - rlay.offset[0]
    ix0 -= rlay.offset[2]
    iy0 -= rlay.offset[1]
    iz0 -= rlay.offset[0]
    if ix0 < 0 or iy0 < 0 or iz0 < 0 or ix1 >= sx or iy1 >= sy or iz1 >= sz:
        return default, True, True
    ix0, iy0, iz0 = rlay.x[ix0], rlay.y[iy0], rlay.z[iz0]
    ix1, iy1, iz1 = rlay.x[ix1], rlay.y[iy1], rlay.z[iz1]
    c00 = rest[iz0 + iy0 + ix0] * (1.0 - fx) + rest[iz0 + iy0 + ix1] * fx
    c01 = rest[iz0 + iy1 + ix0] * (1.0 - fx) + rest[iz0 + iy1 + ix1] * fx
    c10 = rest[iz1 + iy0 + ix0] * (1.0 - fx) + rest[iz1 + iy0 + ix1] * fx
    c11 = rest[iz1 + iy1 + ix0] * (1.0 - fx) + rest[iz1 + iy1 + ix1] * fx
    c0 = c00 * (1.0 - fy) + c01 * fy
    c1 = c10 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz, True, False


@njit(fastmath=False, cache=True, inline="always")
def _inside(rfull, rpi, x0, x1, x2):
    """Whether physical x lies in the rest grid (continuous index within half a voxel)."""
    ux, uy, uz = _affine(rpi, x0, x1, x2)
    return not (ux < -0.5 or uy < -0.5 or uz < -0.5 or ux > rfull[2] - 0.5 or uy > rfull[1] - 0.5
                or uz > rfull[0] - 0.5)


@njit(fastmath=False, cache=True, inline="always")
def _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, lo, hi, presence, ptile,
                dominant):
    """Bone j's start ``T_j^-1 y`` into ``x``: -1 when outside the bone's influence box or in a
    tile without its weight, 2 when the weights there were not read, else 1 when the nearest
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
    jx, jy, jz = gx - wlay.offset[2], gy - wlay.offset[1], gz - wlay.offset[0]
    if jx < 0 or jy < 0 or jz < 0 or jx >= wlay.x.shape[0] or jy >= wlay.y.shape[0] or jz >= wlay.z.shape[0]:
        return 2
    v = wlay.z[jz] + wlay.y[jy] + wlay.x[jx]
    if onehot[v] == _NOT_LOADED:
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
    ix = min(max(int(math.floor(ux + 0.5)), 0), rfull[2] - 1) - rlay.offset[2]
    iy = min(max(int(math.floor(uy + 0.5)), 0), rfull[1] - 1) - rlay.offset[1]
    iz = min(max(int(math.floor(uz + 0.5)), 0), rfull[0] - 1) - rlay.offset[0]
    if ix < 0 or iy < 0 or iz < 0 or ix >= rlay.x.shape[0] or iy >= rlay.y.shape[0] or iz >= rlay.z.shape[0]:
        return 2
    return 1 if body[rlay.z[iz] + rlay.y[iy] + rlay.x[ix]] != 0 else 0


@njit(fastmath=False, cache=True)
def _body_preimage(y0, y1, y2, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, wpi, wfull, wlay, widx,
                   wval, onehot, field, fwd, inv, dq, lo, hi, presence, ptile, blend, winterp, acc, touched, m):
    """A pre-image of physical y in the body, into ``xb``: (1 found, 0 none, 2 weights or body
    not read; residual).  Starts: every bone j's ``T_j^-1 y`` that lies in the body where j has
    the largest weight (a pre-image where another bone dominates is reached from that bone's)."""
    for j in range(fwd.shape[0]):
        code = _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, lo, hi, presence,
                           ptile, True)
        if code != 1 or _in_body(body, rlay, rfull, rpi, x[0], x[1], x[2]) != 1:
            continue
        rn, ms = _solve(y0, y1, y2, x, xb, pout, iterations, tol, wpi, wfull, wlay, widx, wval, onehot,
                        field, fwd, dq, blend, winterp, acc, touched, m)
        if ms:
            return 2, rn
        if rn > tol:
            continue
        inb = _in_body(body, rlay, rfull, rpi, xb[0], xb[1], xb[2])
        if inb != 0:
            return inb, rn  # found, or the body there was not read
    return 0, np.inf


@njit(fastmath=False, cache=True)
def _preimage(y0, y1, y2, have_start, xst, xs, skip, pout, iterations, tol, max_res, wpi, wfull,
              wlay, widx, wval, onehot, field, fwd, inv, dq, lo, hi, presence, ptile, blend, winterp, acc, touched,
              m, x, xb):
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
            code = _bone_start(j, y0, y1, y2, x, inv, wpi, wfull, wlay, widx, wval, onehot, lo, hi,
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
                        onehot, field, fwd, dq, blend, winterp, acc, touched, m)
        if ms:
            miss = True
            break
        if rn < best:
            best = rn
            xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
    return best, miss, tried


@njit(fastmath=False, cache=True)
def _node_row(task, nodes_x, nodes_s, nodes_b, koff, step, seg_nodes, ofull, opm, pout, body, rlay, rfull, rpi,
              widx, wval, onehot, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, blend, winterp,
              iterations, tol, max_res):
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
    acc = np.zeros(fwd.shape[0])
    touched = np.empty(8 * widx.shape[1], np.int64)
    m = np.empty(12)
    x = np.empty(3)
    xb = np.empty(3)
    xs = np.empty(3)
    xst = np.empty(3)
    have = False
    gz = min((kz + koff[0]) * step, ofull[0] - 1)
    gy = min((ky + koff[1]) * step, ofull[1] - 1)
    for kx in range(kx_n):
        if (kx + koff[2]) % seg_nodes == 0:
            have = False
        gx = min((kx + koff[2]) * step, ofull[2] - 1)
        y0, y1, y2 = _affine(opm, gx, gy, gz)
        best, miss, _ = _preimage(y0, y1, y2, have, xst, xs, False, pout, iterations, tol, max_res,
                                  wpi, wfull, wlay, widx, wval, onehot, field, fwd, inv, dq, lo, hi, presence, ptile,
                                  blend, winterp, acc, touched, m, x, xb)
        valid = not miss and best <= max_res and _inside(rfull, rpi, xs[0], xs[1], xs[2])
        in_body = False
        if body.shape[0] > 0 and not miss:
            in_body = valid and _in_body(body, rlay, rfull, rpi, xs[0], xs[1], xs[2]) == 1
            if not in_body:
                code, _ = _body_preimage(y0, y1, y2, x, xb, body, rlay, rfull, rpi, pout, iterations, tol, wpi,
                                         wfull, wlay, widx, wval, onehot, field, fwd, inv, dq, lo, hi,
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


@njit(fastmath=False, cache=True, inline="always")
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
    acc = np.zeros(fwd.shape[0])
    touched = np.empty(8 * widx.shape[1], np.int64)
    m = np.empty(12)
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
    iz0 = min(max(int(math.floor(lo0)), 0), wfull[0] - 1) - wlay.offset[0]
    iy0 = min(max(int(math.floor(lo1)), 0), wfull[1] - 1) - wlay.offset[1]
    ix0 = min(max(int(math.floor(lo2)), 0), wfull[2] - 1) - wlay.offset[2]
    iz1 = min(max(int(math.floor(hi0)) + 1, 0), wfull[0] - 1) - wlay.offset[0]
    iy1 = min(max(int(math.floor(hi1)) + 1, 0), wfull[1] - 1) - wlay.offset[1]
    ix1 = min(max(int(math.floor(hi2)) + 1, 0), wfull[2] - 1) - wlay.offset[2]
    if (iz0 < 0 or iy0 < 0 or ix0 < 0 or iz1 >= wlay.z.shape[0] or iy1 >= wlay.y.shape[0]
            or ix1 >= wlay.x.shape[0] or iz1 - iz0 >= ptile or iy1 - iy0 >= ptile or ix1 - ix0 >= ptile):
        return False
    return not _unloaded(onehot, wlay.x[ix0], wlay.y[iy0], wlay.z[iz0], wlay.x[ix1], wlay.y[iy1], wlay.z[iz1])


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
               onehot, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo, rigid_hi, blend, winterp,
               nearest, iterations, tol, max_res, default, seg, step, nodes_x, nodes_s, nodes_b, cells, koff,
               want_residual):
    """Every voxel of one output row (z, y) of the block.

    Per voxel: first the posed bones whose box holds it (bone priority: a rigid pre-image
    ``T_b^-1 y`` in a cell of b's one-hot weights wins, bone being solid); then by the class of
    its coarse cell: interpolated from the cell's nodes, solved from the interpolated start,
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
    acc = np.zeros(nb)
    touched = np.empty(8 * widx.shape[1], np.int64)
    m = np.empty(12)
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
            there, jx0, jy0, jz0, jx1, jy1, jz1, _, _, _ = _weight_cell(x[0], x[1], x[2], wpi, wfull, wlay,
                                                                        winterp)
            if not there:
                continue
            if _unloaded(onehot, jx0, jy0, jz0, jx1, jy1, jz1):
                continue  # a tile without weight of b (else it would have been read): not b's bone
            if _uniform_bone(onehot, jx0, jy0, jz0, jx1, jy1, jz1) != b:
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
                            onehot, field, fwd, dq, blend, winterp, acc, touched, m)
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
                                      wpi, wfull, wlay, widx, wval, onehot, field, fwd, inv, dq, lo,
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
                                        wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp,
                                        acc, touched, m)
                if not miss and best > _CELL_FACTOR * tol:
                    x[0], x[1], x[2] = xst[0], xst[1], xst[2]
                    rn, miss = _solve(y0, y1, y2, x, xb, pout, iterations, _CELL_FACTOR * tol, wpi,
                                      wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp,
                                      acc, touched, m)
                    if rn < best:
                        best = rn
                        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
                if not miss and best > _CELL_FACTOR * tol:
                    rn, miss, _ = _preimage(y0, y1, y2, False, xst, xb, False, pout, iterations, tol,
                                            max_res, wpi, wfull, wlay, widx, wval, onehot, field, fwd,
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
                                        wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp,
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
                                    wfull, wlay, widx, wval, onehot, field, fwd, dq, blend, winterp,
                                    acc, touched, m)
                    if ms:
                        miss = True
                        break
                    if rn < best:
                        best = rn
                        xs[0], xs[1], xs[2] = xb[0], xb[1], xb[2]
                    if best <= _CELL_FACTOR * tol:
                        break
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
                                  wfull, wlay, widx, wval, onehot, field, fwd, inv, dq, lo, hi, presence,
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
                onehot, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo, rigid_hi, blend,
                winterp, nearest, iterations, tol, max_res, default, seg, step, nodes_x, nodes_s,
                cells, koff, want_residual):
    """Nodes, then cells, then voxel rows of an output block, each stage over rows."""
    nodes_b = np.zeros(nodes_s.shape, np.bool_)
    if step > 1:
        seg_nodes = max(seg // step, 1)
        for task in prange(nodes_s.shape[0] * nodes_s.shape[1]):
            _node_row(task, nodes_x, nodes_s, nodes_b, koff, step, seg_nodes, ofull, opm, pout, body, rlay, rfull,
                      rpi, widx, wval, onehot, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile,
                      blend, winterp, iterations, tol, max_res)
        for task in prange(cells.shape[0] * cells.shape[1]):
            _cell_row(task, cells, nodes_x, nodes_s, koff, step, ofull, opm, pout, widx, wval,
                      onehot, field, wlay, wfull, wpi, ptile, fwd, dq, blend, winterp, tol)
    for task in prange(out.shape[0] * out.shape[1]):
        _voxel_row(task, out, status, residual, ooff, ofull, opm, pout, rest, body, rlay, rfull, rpi, widx,
                   wval, onehot, field, wlay, wfull, wpi, fwd, inv, dq, lo, hi, presence, ptile, rigid_lo, rigid_hi,
                   blend, winterp, nearest, iterations, tol, max_res, default, seg, step, nodes_x,
                   nodes_s, nodes_b, cells, koff, want_residual)


# in memory: rows in parallel threads; in a dask task: one thread (dask runs the blocks in parallel)
_run_parallel = njit(parallel=True, fastmath=False, cache=True)(_run_blocks)
_run_serial = njit(fastmath=False, cache=True)(_run_blocks)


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


def _resident_bytes(tiles: np.ndarray, tile: int, k: int, body: bool) -> int:
    """Resident memory that reading ``tiles`` costs (:func:`_load_tiles`): each tile is
    contiguous in the block's tile-major arrays (:func:`_tiled_layout`), so a tile costs its own
    voxels' weights, indices, one-hot code, rest value (and body mask), whatever the tiles'
    bounding box; tiles not read stay untouched zero pages."""
    return int(len(tiles)) * tile ** 3 * (4 * k + k + 1 + 4 + (1 if body else 0))


class _MemoryBudget:
    """Bytes that the blocks of :func:`deform_chunked` running in this process may hold at once:
    a block waits until its tiles fit beside the others' (a block larger than the whole budget
    runs alone), so that the threads of dask's scheduler do not add up their peaks."""

    def __init__(self, limit: int) -> None:
        import threading

        self.limit = int(limit)
        self.held = 0
        self._cond = threading.Condition()

    def acquire(self, nbytes: int) -> int:
        with self._cond:
            while self.held and self.held + nbytes > self.limit:
                self._cond.wait()
            self.held += nbytes
        return nbytes

    def release(self, nbytes: int) -> None:
        with self._cond:
            self.held -= nbytes
            self._cond.notify_all()


_MEMORY = _MemoryBudget(_PROCESS_MEMORY_BUDGET)


class _TileCache:
    """Decoded tiles of one chunked run's stores, shared by the blocks that this process runs:
    neighbouring output blocks read mostly the same tiles, and decoding a tile costs far more
    than copying it.  Holds at most ``limit`` bytes, least recently used out first; a new run
    (``run``, a token of :func:`deform_chunked`'s call) empties it, so that no tile outlives the
    run that read it (beyond the next run's first tile, in a worker that a finished run leaves)."""

    def __init__(self, limit: int) -> None:
        import threading
        from collections import OrderedDict

        self.limit = int(limit)
        self.held = 0
        self._run = ""
        self._tiles: OrderedDict[tuple[int, ...], tuple[np.ndarray, ...]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, run: str, key: tuple[int, ...], load: Any) -> tuple[np.ndarray, ...]:
        """The arrays of tile ``key`` of run ``run``: cached, else ``load()`` (outside the lock,
        so that threads decode in parallel), kept while they fit."""
        with self._lock:
            if run != self._run:
                self._empty(run)
            hit = self._tiles.get(key)
            if hit is not None:
                self._tiles.move_to_end(key)
                return hit
        value = tuple(load())
        nbytes = sum(a.nbytes for a in value)
        with self._lock:
            if run == self._run and key not in self._tiles and nbytes <= self.limit:
                self._tiles[key] = value
                self.held += nbytes
                while self.held > self.limit:
                    _, old = self._tiles.popitem(last=False)
                    self.held -= sum(a.nbytes for a in old)
        return value

    def forget(self, run: str) -> None:
        """Drop the tiles of ``run`` (its end)."""
        with self._lock:
            if run == self._run:
                self._empty("")

    def _empty(self, run: str) -> None:
        self._tiles.clear()
        self.held = 0
        self._run = run


_TILES = _TileCache(_TILE_CACHE_BYTES)


@dataclass(frozen=True)
class _TileArrays:
    """The tiles of a chunked block in tile-major flat arrays (:func:`_load_tiles`)."""

    layout: _Layout  # of the tiles' bounding box (weight grid; the rest grid too when shared)
    idx: np.ndarray  # (N, k) uint8 bone indices
    w: np.ndarray  # (N, k) float32 weights
    onehot: np.ndarray  # (N,) uint8 one-hot codes, _NOT_LOADED in tiles not read
    rest: np.ndarray | None  # (N,) float32 rest image on a shared grid, else None
    body: np.ndarray  # (N,) uint8 body mask on a shared grid with ``body``, else empty
    parts: tuple[slice, ...]  # element ranges of the tiles read


def _load_tiles(tiles: np.ndarray, tile: int, shape: tuple[int, int, int], indices: Any, weights: Any,
                rest: Any = None, body: Any = None, *, cache: _TileCache | None = None,
                run: str = "") -> _TileArrays:
    """Read the weights of ``tiles`` (zyx tile indices) into tile-major arrays over their
    bounding box (:func:`_tiled_layout`): each tile read fills its own contiguous elements, and the
    others stay untouched zero pages (marked not loaded in the one-hot map), so resident memory
    follows the tiles read (:func:`_resident_bytes`), not their bounding box.

    ``indices`` and ``weights`` are the weight store's (opened) arrays; with ``rest`` (the rest
    image's array, on the weights' grid) the rest image of the same tiles follows on the same
    layout, and with ``body`` (its body mask's array) the body mask.  The kernel reads a rest value
    only around a point whose weights it read (:func:`_hull_loaded` for interpolated cells), so
    the unread tiles' zeros are never used.  With ``cache``, decoded tiles of run ``run`` are
    taken from it and kept in it.
    """
    full = np.asarray(shape)
    t0 = tiles.min(axis=0)
    start = t0 * tile
    stop = np.minimum((tiles.max(axis=0) + 1) * tile, full)
    extent = tuple(int(n) for n in stop - start)
    nt = [-(-n // tile) for n in extent]
    cube = tile ** 3
    n = nt[0] * nt[1] * nt[2] * cube
    k = int(indices.shape[3])
    idx = _lazy_zeros((n, k), np.uint8)
    wv = _lazy_zeros((n, k), np.float32)
    onehot = _lazy_zeros((n,), np.uint8)  # _NOT_LOADED
    rest_v = _lazy_zeros((n,), np.float32) if rest is not None else None
    mask = _lazy_zeros((n if body is not None and rest is not None else 0,), np.uint8)
    parts = []
    for t in tiles:
        g0 = t * tile
        g1 = np.minimum(g0 + tile, full)
        src = tuple(slice(int(a), int(b)) for a, b in zip(g0, g1, strict=True))
        sub = tuple(slice(0, int(b - a)) for a, b in zip(g0, g1, strict=True))
        rel = t - t0
        slot = int((rel[0] * nt[1] + rel[1]) * nt[2] + rel[2])
        part = slice(slot * cube, (slot + 1) * cube)
        parts.append(part)
        load = partial(_decode_tile, src, indices, weights, rest, body if mask.size else None)
        arrays = load() if cache is None else cache.get(run, tuple(int(v) for v in t), load)
        idx[part].reshape(tile, tile, tile, k)[sub] = arrays[0]
        wv[part].reshape(tile, tile, tile, k)[sub] = arrays[1]
        onehot[part].reshape(tile, tile, tile)[sub] = arrays[2]
        if rest_v is not None:
            rest_v[part].reshape(tile, tile, tile)[sub] = arrays[3]
            if mask.size:
                mask[part].reshape(tile, tile, tile)[sub] = arrays[4]
    return _TileArrays(_tiled_layout(extent, tile, start), idx, wv, onehot, rest_v, mask, tuple(parts))


def _lazy_zeros(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """Zeros whose memory becomes resident only in the pages written: anonymous memory without
    transparent huge pages (numpy asks for huge pages for large arrays, and then every tile
    written into a block's bounding box would make whole 2 MiB pages resident)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if nbytes == 0:
        return np.zeros(shape, dtype)
    buf = mmap.mmap(-1, nbytes)
    if hasattr(mmap, "MADV_NOHUGEPAGE"):
        buf.madvise(mmap.MADV_NOHUGEPAGE)
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _decode_tile(src: tuple[slice, ...], indices: Any, weights: Any, rest: Any,
                 body: Any) -> tuple[np.ndarray, ...]:
    """One tile of the stores' arrays: indices, weights, one-hot codes, then (with ``rest``) the
    rest image and (with ``body``) the body mask."""
    ti = np.asarray(indices[src], dtype=np.uint8)
    tw = np.asarray(weights[src], dtype=np.float32)
    arrays = [ti, tw, _one_hot_map(ti, tw)]
    if rest is not None:
        arrays.append(np.asarray(rest[src], dtype=np.float32))
        if body is not None:
            arrays.append(np.asarray(body[src], dtype=np.uint8))
    return tuple(arrays)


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


def _deform_and_store(template: np.ndarray, *, params: dict[str, Any], out_path: str,
                      block_info: Any = None) -> np.ndarray:
    """One task of :func:`deform_chunked`: deform the block, write it to the output store's image
    and valid arrays; returns its count of valid voxels, shape (1, 1, 1)."""
    import zarr

    out = _deform_block(template, params=params, block_info=block_info)
    (z0, z1), (y0, y1), (x0, x1) = block_info[0]["array-location"]
    where = (slice(z0, z1), slice(y0, y1), slice(x0, x1))
    group = zarr.open_group(store=out_path, mode="r+")
    valid = np.isfinite(out)
    group["0"][where] = np.where(valid, out, np.float32(params["default"]))
    group["labels/valid/0"][where] = valid.astype(np.uint8)
    return np.full((1, 1, 1), int(np.count_nonzero(valid)), np.int64)


def _deform_block(template: np.ndarray, *, params: dict[str, Any], block_info: Any = None) -> np.ndarray:
    """Deform one output block; NaN marks voxels without a pre-image.

    Reads the weight tiles of :func:`_block_tiles` (not their whole bounding box: bones that move
    far apart would make it many times the block) and the rest image of the same tiles when it
    shares the weights' grid (the workflow's case; otherwise the rest box under them); a voxel whose
    solve needs an unread tile grows the margin (``pad``, times 4 up to ``_MAX_GROW``) and the
    block is computed again; a voxel that still needs one then gets no pre-image.  A block that
    needs more than ``_BLOCK_TILE_BUDGET`` tiles is halved across its rows (along z or y,
    at coarse-cell boundaries, so that every node row keeps its warm-start chain: the halves give
    the block's result wherever their own tiles hold the solves) and the halves are computed one
    after the other, which keeps a block's tiles few where a pose spreads its pre-images far
    apart (not below any set size: one cell row still reads a tile per bone); and the blocks running at
    once in a process hold at most ``_PROCESS_MEMORY_BUDGET`` bytes of tiles together
    (:class:`_MemoryBudget`; one larger than that runs alone).  A block's tiles are contiguous in
    its arrays (:func:`_tiled_layout`), so a tile costs its own data (6.5 MB for a 64-voxel tile
    with 4 weights and a body mask), and decoded tiles are shared with the blocks that follow
    (:class:`_TileCache`, ``_TILE_CACHE_BYTES`` per process): a process holds at most about
    those two budgets of tiles.
    """
    info = block_info[0]
    (oz0, oz1), (oy0, oy1), (ox0, ox1) = info["array-location"]
    context = _BlockContext(
        params=params, out_grid=_grid_from_geometry(params["out_geom"]),
        rest_grid=_grid_from_geometry(params["rest_geom"]), w_grid=_grid_from_geometry(params["w_geom"]),
        stores=_Stores.open(params),
    )
    out, status = _deform_region(context, (oz0, oy0, ox0), (oz1, oy1, ox1))
    out[status != _VALID] = np.nan
    return out


@dataclass(frozen=True)
class _Stores:
    """The arrays that a chunked block reads, opened once per block (opening a zarr array reads
    its metadata, which costs more than decoding a tile)."""

    indices: Any
    weights: Any
    rest: Any
    body: Any  # None without a body mask

    @classmethod
    def open(cls, params: Mapping[str, Any]) -> _Stores:
        import zarr

        rest_g = zarr.open_group(store=params["rest_path"], mode="r")
        w_g = zarr.open_group(store=params["weights_path"], mode="r")
        return cls(w_g["indices"], w_g["weights"], rest_g["0"], rest_g["labels/body/0"] if params["body"] else None)


@dataclass(frozen=True)
class _BlockContext:
    """What every region of a chunked block reads: the run's parameters, grids and stores."""

    params: dict[str, Any]
    out_grid: _Grid
    rest_grid: _Grid
    w_grid: _Grid
    stores: _Stores

    @property
    def shared_grid(self) -> bool:
        return self.rest_grid.shape == self.w_grid.shape and bool(
            np.allclose(self.rest_grid.to_phys, self.w_grid.to_phys, atol=1e-6))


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
    grow = 1
    while True:
        pad = params["pad"] * grow
        tiles = _block_tiles(corners_phys, mats, params["lo"], params["hi"], params["presence"], w_grid,
                             tile, pad)
        halves = _split_region(start, stop, params["coarse"]) if len(tiles) > _BLOCK_TILE_BUDGET else None
        if not len(tiles) or halves is not None:
            out = np.full(shape, np.float32(params["default"]))
            status = np.zeros(shape, np.uint8)  # no bone can reach the region: no pre-image
            for lo_, hi_ in halves or ():
                part = tuple(slice(a - s0, b - s0) for a, b, s0 in zip(lo_, hi_, start, strict=True))
                out[part], status[part] = _deform_region(context, lo_, hi_)
            break
        held = _MEMORY.acquire(_resident_bytes(tiles, tile, int(context.stores.indices.shape[3]), params["body"]))
        try:
            out, status, nodes_s = _deform_tiles(context, start, stop, tiles)
        finally:
            _MEMORY.release(held)
        everything = len(tiles) == int(np.prod(params["presence"].shape[:3]))
        if not (np.any(status == _MISS) or np.any(nodes_s == _MISS)) or everything or grow >= _MAX_GROW:
            break
        grow *= 4
    return out, status


def _deform_tiles(context: _BlockContext, start: tuple[int, int, int], stop: tuple[int, int, int],
                  tiles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read ``tiles`` and run the kernel over the output voxels [start, stop): image, status and
    the coarse nodes' status."""
    params = context.params
    out_grid, rest_grid, w_grid = context.out_grid, context.rest_grid, context.w_grid
    mats: _BoneMatrices = params["mats"]
    tile = params["segment"]
    shape = tuple(b - a for a, b in zip(start, stop, strict=True))
    out = np.full(shape, np.float32(params["default"]))
    status = np.zeros(shape, np.uint8)
    shared = context.shared_grid
    stores = context.stores
    read = _load_tiles(tiles, tile, w_grid.shape, stores.indices, stores.weights, stores.rest if shared else None,
                       stores.body if shared else None, cache=_TILES, run=params["run"])
    if shared:  # the rest image read tile by tile with the weights
        rest, body, rlay = read.rest, read.body, read.layout
    else:  # the rest box under the tiles' bounding box
        w_start = read.layout.offset
        w_stop = w_start + np.array([len(read.layout.z), len(read.layout.y), len(read.layout.x)])
        rs, re_ = _rest_region(rest_grid, w_grid, w_start, w_stop, params["pad"])
        region = tuple(slice(int(a), int(b)) for a, b in zip(rs, re_, strict=True))
        rest_box = np.ascontiguousarray(stores.rest[region], dtype=np.float32)
        rest, rlay = rest_box.reshape(-1), _dense_layout(rest_box.shape, rs)
        body = (np.ascontiguousarray(stores.body[region], dtype=np.uint8).reshape(-1)
                if stores.body is not None else np.zeros(0, np.uint8))
    field = _field_for(read.idx, read.w, mats, _blend_name(params["blend"]),
                       _WEIGHT_INTERPOLATIONS[params["winterp"]], params["coarse"], read.parts)
    nodes_x, nodes_s, cells, koff = _coarse_arrays(start, stop, out_grid.shape, params["coarse"])
    residual = np.empty(shape, np.float32)
    _run_serial(
        out, status, residual, np.asarray(start, np.int64),
        np.asarray(out_grid.shape, np.int64), out_grid.to_phys[:3].copy(),
        np.ascontiguousarray(out_grid.to_index[:3, :3]), rest, body, rlay,
        np.asarray(rest_grid.shape, np.int64), rest_grid.to_index[:3].copy(), read.idx, read.w, read.onehot,
        field, read.layout, np.asarray(w_grid.shape, np.int64), w_grid.to_index[:3].copy(),
        mats.forward, mats.inverse, mats.dual_quat, params["lo"], params["hi"], params["presence"], tile,
        params["rigid_lo"], params["rigid_hi"], params["blend"], params["winterp"], False,
        params["iterations"], params["tolerance"], params["max_residual"], params["default"],
        params["segment"], max(params["coarse"], 1), nodes_x, nodes_s, cells, koff, False,
    )
    return out, status, nodes_s
