"""Per-bone geometry from a label map: surfaces, representative volumes and oriented boxes.

Everything is physical (LPS mm): voxel positions go through the label map's origin, spacing
and direction, never the bare array index.  The oriented bounding box (OBB) is the one of
Rhee et al. (2007, section 4.2): its axes are the eigenvectors of the covariance of the bone's
voxel centres, largest variance first.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi
from skimage.measure import marching_cubes

from volpipe.io import InputError
from volpipe.skeleton import Skeleton
from volpipe.spatial import apply_matrix, index_to_physical_matrix, voxel_points

__all__ = ["bone_surface", "bone_summaries", "bone_ends", "representative_volume", "oriented_box"]


def _label_array(labels: sitk.Image) -> np.ndarray:
    arr = sitk.GetArrayViewFromImage(labels)
    if arr.dtype.kind not in "iu":
        raise InputError(
            f"label map must have an integer pixel type, got {labels.GetPixelIDTypeAsString()}"
        )
    return arr


def bone_surface(
    labels: sitk.Image, label: int, *, smooth: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle surface of one bone, in physical LPS millimetres.

    Parameters
    ----------
    labels : SimpleITK.Image
        Integer label map.
    label : int
        The bone's label value.
    smooth : bool
        Whether to extract the 0.5 level of the mask blurred by a Gaussian of 0.5 voxel (a
        smoother surface) instead of the raw binary mask.

    Returns
    -------
    vertices : ndarray of shape (V, 3)
        LPS mm, through the label map's origin, spacing and direction.
    faces : ndarray of shape (F, 3), int64
        Vertex indices, oriented so that normals (right-hand rule) point out of the bone; the
        surface is closed, also where the bone touches the edge of the grid.

    Raises
    ------
    InputError
        If no voxel carries ``label``.
    """
    arr = _label_array(labels)
    mask = arr == label
    if not mask.any():
        raise InputError(f"label map: label {label} has no voxel, so it has no surface")
    # crop to the bone, with a margin, and pad so that the surface closes at the grid edge
    lo = np.maximum(np.argwhere(mask).min(axis=0) - 2, 0)
    hi = np.minimum(np.argwhere(mask).max(axis=0) + 3, mask.shape)
    crop = np.pad(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1).astype(np.float32)
    field = ndi.gaussian_filter(crop, 0.5) if smooth else crop
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    verts, faces, _, _ = marching_cubes(field, level=0.5, spacing=tuple(spacing_zyx))
    index_xyz = (verts / spacing_zyx + lo - 1)[:, ::-1]
    vertices = apply_matrix(index_to_physical_matrix(labels), index_xyz)
    faces = faces.astype(np.int64)
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a triangle mesh (positive for outward-facing triangles)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def oriented_box(points: np.ndarray, *, voxel_axes: np.ndarray | None = None) -> dict[str, Any]:
    """Principal-axis oriented bounding box of a point set.

    Parameters
    ----------
    points : ndarray of shape (N, 3)
        Physical points (voxel centres).
    voxel_axes : ndarray of shape (3, 3), optional
        Columns are the physical edge vectors of one voxel (direction times spacing); when
        given, each extent grows by half the grid's step along that axis (the harmonic step
        ``1 / sum_i |a . e_i| / |e_i|^2``), a correction for the half voxel between the extreme
        voxel centres and the true surface; a one-voxel-thick bone keeps a non-zero extent.

    Returns
    -------
    dict
        ``center`` (3,), ``axes`` (3, 3) rows = unit principal axes, largest variance first,
        right-handed, each axis' largest component positive for the first two, and
        ``extents`` (3,) full lengths in mm along those axes.
    """
    pts = np.asarray(points, dtype=float)
    mean = pts.mean(axis=0)
    centred = pts - mean
    cov = centred.T @ centred / max(len(pts), 1)
    evals, evecs = np.linalg.eigh(cov)
    axes = evecs[:, np.argsort(evals)[::-1]].T.copy()
    for i in range(2):
        if axes[i, np.argmax(np.abs(axes[i]))] < 0:
            axes[i] = -axes[i]
    axes[2] = np.cross(axes[0], axes[1])
    proj = centred @ axes.T
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    extents = hi - lo
    if voxel_axes is not None:
        edges = np.asarray(voxel_axes, dtype=float)
        step = 1.0 / np.sum(np.abs(axes @ edges) / np.sum(edges**2, axis=0), axis=1)
        extents = extents + 0.5 * step
    center = mean + 0.5 * (lo + hi) @ axes
    return {"center": center, "axes": axes, "extents": extents}


def bone_summaries(labels: sitk.Image, skeleton: Skeleton) -> dict[str, dict[str, Any]]:
    """Size, position and oriented box of every bone.

    Parameters
    ----------
    labels : SimpleITK.Image
        Integer label map with the skeleton's label values.
    skeleton : Skeleton
        The bones.

    Returns
    -------
    dict of str to dict
        Per bone name, in topological order: ``label``; ``voxels`` (int); ``volume_mm3``;
        ``centroid`` [x, y, z] (mean of the voxel centres); ``obb`` (see :func:`oriented_box`:
        ``center``, ``axes`` 3x3 rows, ``extents`` full lengths in mm); ``ends``: the two ends
        of the box's long axis, ``[proximal, distal]``, where proximal is the end nearer the
        parent's centroid (for the root: the end farther from its children's centroids).
        All LPS mm, as plain lists.

    Raises
    ------
    InputError
        Naming the bones that have no voxel.
    """
    arr = _label_array(labels)
    counts = np.bincount(arr.ravel().astype(np.int64), minlength=max(skeleton.labels.values()) + 1)
    empty = [n for n in skeleton.names if counts[skeleton.labels[n]] == 0]
    if empty:
        raise InputError(f"label map: bones {empty} have no voxel")
    m = index_to_physical_matrix(labels)
    voxel_volume = float(abs(np.linalg.det(m[:3, :3])))
    out: dict[str, dict[str, Any]] = {}
    boxes: dict[str, dict[str, Any]] = {}
    centroids: dict[str, np.ndarray] = {}
    for name in skeleton.names:
        value = skeleton.labels[name]
        pts = voxel_points(labels, arr == value)
        centroids[name] = pts.mean(axis=0)
        boxes[name] = oriented_box(pts, voxel_axes=m[:3, :3])
        out[name] = {
            "label": value,
            "voxels": int(counts[value]),
            "volume_mm3": float(counts[value] * voxel_volume),
            "centroid": centroids[name].tolist(),
        }
    for name in skeleton.names:
        box = boxes[name]
        half = 0.5 * box["extents"][0] * box["axes"][0]
        ends = np.stack([box["center"] - half, box["center"] + half])
        parent = skeleton.bone(name).parent
        if parent is not None:
            proximal_first = np.linalg.norm(ends[0] - centroids[parent]) <= np.linalg.norm(
                ends[1] - centroids[parent]
            )
        else:
            kids = [centroids[c.name] for c in skeleton.children(name)]
            if kids:
                target = np.mean(kids, axis=0)
                proximal_first = np.linalg.norm(ends[0] - target) >= np.linalg.norm(
                    ends[1] - target
                )
            else:
                proximal_first = True
        if not proximal_first:
            ends = ends[::-1]
        out[name]["obb"] = {
            "center": box["center"].tolist(),
            "axes": box["axes"].tolist(),
            "extents": box["extents"].tolist(),
        }
        out[name]["ends"] = [ends[0].tolist(), ends[1].tolist()]
    return out


def representative_volume(
    labels: sitk.Image, label: int, *, dilate_mm: float = 0.0
) -> np.ndarray:
    """Voxels that represent one bone (for its registration): the bone, optionally dilated.

    Parameters
    ----------
    labels : SimpleITK.Image
        Integer label map.
    label : int
        The bone's label value.
    dilate_mm : float
        Physical radius (mm, through the spacing) by which the mask is grown, to include the
        bone's surrounding edge; 0 keeps the bone only.

    Returns
    -------
    ndarray of bool, shape (Z, Y, X)
        The mask, indexed like ``sitk.GetArrayFromImage(labels)``.

    Raises
    ------
    InputError
        If no voxel carries ``label`` or ``dilate_mm`` is negative.
    """
    if dilate_mm < 0 or not np.isfinite(dilate_mm):
        raise InputError(f"representative_volume: dilate_mm must be >= 0, got {dilate_mm!r}")
    mask = _label_array(labels) == label
    if not mask.any():
        raise InputError(f"label map: label {label} has no voxel")
    if dilate_mm == 0:
        return mask.copy()
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    pad = int(np.ceil(dilate_mm / spacing_zyx.min())) + 1
    lo = np.maximum(np.argwhere(mask).min(axis=0) - pad, 0)
    hi = np.minimum(np.argwhere(mask).max(axis=0) + pad + 1, mask.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    dist = ndi.distance_transform_edt(~mask[box], sampling=spacing_zyx)
    out = np.zeros_like(mask)
    out[box] = dist <= dilate_mm
    return out


def bone_ends(summary: Mapping[str, Any], name: str) -> np.ndarray:
    """The two ends of a bone along its long axis, shape (2, 3), LPS mm.

    Parameters
    ----------
    summary : mapping
        One bone's entry of :func:`bone_summaries` (or of ``bones.json``): its ``"ends"``, or
        else the ends of its OBB's principal axis.
    name : str
        The bone, for messages.
    """
    ends = summary.get("ends")
    if isinstance(ends, Mapping):
        ends = list(ends.values())
    if ends is not None:
        arr = np.asarray(ends, dtype=float)
        if arr.shape != (2, 3):
            raise InputError(f"bone summaries: bone {name!r} 'ends' must be two 3-D points")
        return arr
    obb = summary.get("obb")
    if not isinstance(obb, Mapping) or not {"center", "axes", "extents"} <= set(obb):
        raise InputError(f"bone summaries: bone {name!r} has neither 'ends' nor a full 'obb'")
    centre = np.asarray(obb["center"], dtype=float)
    axis = np.asarray(obb["axes"], dtype=float)[0]
    half = 0.5 * float(np.asarray(obb["extents"], dtype=float)[0])
    return np.array([centre - half * axis, centre + half * axis])
