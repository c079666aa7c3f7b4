"""Physical space: image grids in LPS millimetres and 4x4 rigid transforms.

Conventions used across volpipe
-------------------------------
* Arrays from SimpleITK are indexed ``[z, y, x]``; physical points are ``(x, y, z)`` in LPS mm.
  ``physical = origin + direction @ (spacing * index_xyz)``, as ``TransformIndexToPhysicalPoint``.
* A 4x4 matrix ``T`` maps a base-pose physical point (homogeneous column vector) to the physical
  point of the same material in another pose: ``p_pose = T @ [p_base, 1]``.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

__all__ = [
    "index_to_physical_matrix",
    "physical_to_index_matrix",
    "voxel_points",
    "grid_points",
    "physical_to_continuous_index",
    "apply_matrix",
    "rigid_matrix",
    "matrix_from_sitk",
    "sitk_from_matrix",
    "rotation_matrix",
    "invert_rigid",
    "rotation_angle_deg",
]


def index_to_physical_matrix(image: sitk.Image) -> np.ndarray:
    """4x4 matrix taking a homogeneous (x, y, z) voxel index to its LPS physical point."""
    d = np.array(image.GetDirection(), dtype=float).reshape(3, 3)
    s = np.array(image.GetSpacing(), dtype=float)
    m = np.eye(4)
    m[:3, :3] = d * s[None, :]
    m[:3, 3] = image.GetOrigin()
    return m


def physical_to_index_matrix(image: sitk.Image) -> np.ndarray:
    """4x4 matrix taking an LPS physical point to its continuous (x, y, z) voxel index."""
    return np.linalg.inv(index_to_physical_matrix(image))


def voxel_points(image: sitk.Image, mask: np.ndarray) -> np.ndarray:
    """Physical points of the voxels where ``mask`` (indexed ``[z, y, x]``) is true.

    Returns
    -------
    ndarray of shape (N, 3)
        LPS mm, in C order of the mask.
    """
    zyx = np.argwhere(mask)
    return apply_matrix(index_to_physical_matrix(image), zyx[:, ::-1].astype(float))


def grid_points(image: sitk.Image) -> np.ndarray:
    """Physical points of every voxel, as an array of shape (Z, Y, X, 3)."""
    nx, ny, nz = image.GetSize()
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([x, y, z], axis=-1).reshape(-1, 3).astype(float)
    return apply_matrix(index_to_physical_matrix(image), idx).reshape(nz, ny, nx, 3)


def physical_to_continuous_index(image: sitk.Image, points: np.ndarray) -> np.ndarray:
    """Continuous (x, y, z) indices of physical points, shape (..., 3)."""
    return apply_matrix(physical_to_index_matrix(image), points)


def apply_matrix(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine matrix to points of shape (..., 3)."""
    pts = np.asarray(points, dtype=float)
    m = np.asarray(matrix, dtype=float)
    return np.einsum("...j,ij->...i", pts, m[:3, :3]) + m[:3, 3]


def rotation_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about unit ``axis`` (right-handed)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def rigid_matrix(rotation: np.ndarray, translation: np.ndarray, *, center: np.ndarray | None = None) -> np.ndarray:
    """4x4 matrix ``x -> R (x - c) + c + t`` (``c`` defaults to the origin)."""
    m = np.eye(4)
    r = np.asarray(rotation, dtype=float)
    c = np.zeros(3) if center is None else np.asarray(center, dtype=float)
    m[:3, :3] = r
    m[:3, 3] = c - r @ c + np.asarray(translation, dtype=float)
    return m


def invert_rigid(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 matrix."""
    r = matrix[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ matrix[:3, 3]
    return out


def rotation_angle_deg(matrix: np.ndarray) -> float:
    """Angle in degrees of the rotation part of a 4x4 (or 3x3) matrix."""
    r = np.asarray(matrix)[:3, :3]
    c = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def matrix_from_sitk(transform: sitk.Transform) -> np.ndarray:
    """The 4x4 matrix of a SimpleITK affine-like transform (rigid, versor, Euler, affine).

    A SimpleITK registration transform maps fixed-image points to moving-image points; with the
    base pose as the fixed image this is exactly volpipe's base -> pose matrix.
    """
    probes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    mapped = np.array([transform.TransformPoint(tuple(p)) for p in probes])
    m = np.eye(4)
    m[:3, 3] = mapped[0]
    m[:3, :3] = (mapped[1:] - mapped[0]).T
    return m


def sitk_from_matrix(matrix: np.ndarray) -> sitk.AffineTransform:
    """A SimpleITK AffineTransform equal to the 4x4 ``matrix``."""
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(tuple(float(v) for v in np.asarray(matrix)[:3, :3].ravel()))
    tx.SetTranslation(tuple(float(v) for v in np.asarray(matrix)[:3, 3]))
    return tx


def physical_bounds(image: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned physical bounding box (min, max corners, LPS mm) of an image's voxel centres."""
    nx, ny, nz = image.GetSize()
    corners = np.array([[i, j, k] for i in (0, nx - 1) for j in (0, ny - 1) for k in (0, nz - 1)], dtype=float)
    pts = apply_matrix(index_to_physical_matrix(image), corners)
    return pts.min(axis=0), pts.max(axis=0)


def check_compatible_grids(
    reference: sitk.Image,
    other: sitk.Image,
    *,
    what: str,
    min_overlap: float = 0.5,
    max_spacing_ratio: float = 3.0,
) -> None:
    """Raise if ``other`` cannot safely be compared with ``reference`` in physical space.

    Two scans of a subject may have different grids (volpipe works in physical space), but they
    must overlap and have comparable voxel sizes.

    Parameters
    ----------
    reference, other : SimpleITK.Image
        The base-pose scan and another scan.
    what : str
        Names ``other`` in the message (its file, say).
    min_overlap : float
        Smallest accepted fraction of the smaller bounding box's volume shared by both.
    max_spacing_ratio : float
        Largest accepted ratio between the two images' voxel sizes along any axis.

    Raises
    ------
    volpipe.io.InputError
        If the field of view overlaps too little or the voxel sizes differ too much.
    """
    from volpipe.io import InputError

    lo_a, hi_a = physical_bounds(reference)
    lo_b, hi_b = physical_bounds(other)
    inter = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)
    vol_a, vol_b = np.prod(hi_a - lo_a), np.prod(hi_b - lo_b)
    overlap = float(np.prod(inter) / max(min(vol_a, vol_b), 1e-9))
    if overlap < min_overlap:
        raise InputError(
            f"{what}: its field of view overlaps the base scan's by only {overlap:.0%} "
            f"(at least {min_overlap:.0%} needed); is it the same subject and session?"
        )
    ratio = np.array(other.GetSpacing()) / np.array(reference.GetSpacing())
    worst = float(np.max(np.maximum(ratio, 1 / ratio)))
    if worst > max_spacing_ratio:
        raise InputError(
            f"{what}: voxel spacing {tuple(round(s, 3) for s in other.GetSpacing())} differs from the "
            f"base scan's {tuple(round(s, 3) for s in reference.GetSpacing())} by a factor {worst:.1f} "
            f"(at most {max_spacing_ratio} can be resampled safely)"
        )
