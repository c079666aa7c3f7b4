"""Synthetic scene parts shared by the tests (``conftest`` and the test modules import them)."""

from __future__ import annotations

from typing import Any

import numpy as np
import SimpleITK as sitk

from volpipe.spatial import grid_points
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
