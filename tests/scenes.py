"""Synthetic scene parts shared by the tests (``conftest`` and the test modules import them)."""

from __future__ import annotations

from typing import Any

import numpy as np
import SimpleITK as sitk

from volpipe.io import image_geometry
from volpipe.spatial import grid_points, rotation_matrix
from volpipe.weights import VoxelWeights


def along_axis(grid: sitk.Image, column: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The grid's points (Z, Y, X, 3), its central voxel's point, the direction's ``column``
    axis and every point's coordinate along that axis from the centre (mm)."""
    pts = grid_points(grid)
    nx, ny, nz = grid.GetSize()
    center = pts[nz // 2, ny // 2, nx // 2]
    axis = np.array(grid.GetDirection()).reshape(3, 3)[:, column]
    return pts, center, axis, (pts - center) @ axis


def on_grid(array: np.ndarray, grid: sitk.Image) -> sitk.Image:
    """``array`` (Z, Y, X) as an image with ``grid``'s origin, spacing and direction."""
    image = sitk.GetImageFromArray(array)
    image.CopyInformation(grid)
    return image


def smoothstep_weights(s: np.ndarray, half_mm: float, geometry: dict[str, Any]) -> VoxelWeights:
    """Weights of two bones, "a" where ``s < 0`` and "b" where ``s > 0``, blended by a smoothstep
    over ``|s| < half_mm`` (``s``: signed mm along the bones' axis, per voxel); the larger weight
    first, an unused second slot pointing at the first bone."""
    t = np.clip((s + half_mm) / (2 * half_mm), 0.0, 1.0)
    wb = (3 * t**2 - 2 * t**3).astype(np.float32)
    wa = (1 - wb).astype(np.float32)
    first_b = wb > wa
    idx = np.stack([np.where(first_b, 1, 0), np.where(first_b, 0, 1)], -1).astype(np.uint8)
    w = np.stack([np.maximum(wa, wb), np.minimum(wa, wb)], -1).astype(np.float32)
    idx[..., 1] = np.where(w[..., 1] > 0, idx[..., 1], idx[..., 0])
    return VoxelWeights(idx, w, ["a", "b"], geometry, method="test")


def oblique_grid() -> sitk.Image:
    """A small oblique, anisotropic grid (28 x 22 x 20 voxels, x y z)."""
    img = sitk.Image([28, 22, 20], sitk.sitkFloat32)
    img.SetSpacing((0.9, 0.8, 1.1))
    img.SetOrigin((-8.0, 15.0, 3.0))
    img.SetDirection(tuple(rotation_matrix([1.0, -2.0, 2.5], 0.3).ravel()))
    return img


def two_bone_limb(grid: sitk.Image, *, blend_mm: float) -> dict[str, Any]:
    """A textured cylinder of flesh along the grid's x axis holding two bones, "a" (label 1) where
    the coordinate along the axis is negative and "b" (label 2) where it is positive, with a gap of
    ``2 * blend_mm`` between them, blended by :func:`smoothstep_weights` over that gap.

    Returns
    -------
    dict
        ``rest`` (Z, Y, X) float array, ``labels`` (uint16), ``body`` (bool), ``weights``
        (VoxelWeights), ``center`` (the grid's central point, mm) and ``hinge`` (the grid's z
        axis, across the limb).
    """
    pts, center, axis, s = along_axis(grid, 0)
    radial = np.linalg.norm(pts - center - s[..., None] * axis, axis=-1)
    body = (radial < 6.5) & (np.abs(s) < 10.5)
    texture = 60 + 15 * np.sin(0.7 * pts[..., 0]) * np.cos(0.5 * pts[..., 1]) + 10 * np.sin(0.6 * pts[..., 2])
    bone = (radial < 2.5) & (np.abs(s) > blend_mm) & (np.abs(s) < 9.0)
    return {"rest": np.where(body, texture, 0.0) + np.where(bone, 80.0, 0.0),
            "labels": np.where(bone & (s < 0), 1, np.where(bone & (s > 0), 2, 0)).astype(np.uint16),
            "body": body, "weights": smoothstep_weights(s, blend_mm, image_geometry(grid)), "center": center,
            "hinge": np.array(grid.GetDirection()).reshape(3, 3)[:, 2]}
