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
    return pts @ matrix[:3, :3].T + matrix[:3, 3]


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
