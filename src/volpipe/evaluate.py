"""Agreement of a reposed (deformed) volume with a real scan of the same pose.

All distances are physical millimetres (SimpleITK distance maps use the spacing; the direction
matrix is a rotation, so distances need no reorientation).  Figures are plain Python floats
(NaN when a figure is undefined, e.g. the correlation of a constant image).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import SimpleITK as sitk

from volpipe.io import InputError, same_geometry
from volpipe.spatial import grid_points

__all__ = ["compare_to_scan", "ncc", "dice", "mean_surface_distance"]


def compare_to_scan(
    reposed: sitk.Image,
    scan: sitk.Image,
    *,
    valid: sitk.Image | None = None,
    reposed_labels: sitk.Image | None = None,
    true_labels: sitk.Image | None = None,
    skeleton: Any = None,
    body_threshold: float | None = None,
    joint_centers: np.ndarray | None = None,
    near_joint_mm: float = 6.0,
    smoothing_mm: float = 1.0,
) -> dict[str, Any]:
    """Figures of agreement between a reposed volume and the scan of that pose.

    Parameters
    ----------
    reposed : SimpleITK.Image
        Deformed base volume; resampled (linear) onto the scan grid if its grid differs.
    scan : SimpleITK.Image
        Real scan of the pose.
    valid : SimpleITK.Image, optional
        uint8 mask of reposed voxels that have a pre-image; the raw correlations (``ncc_body``,
        ``ncc_near_joints``) are computed only there, the smoothed ones (``ncc_smoothed``,
        ``ncc_smoothed_near_joints``) over every voxel of their region (a voxel without a
        pre-image counts with the value it holds, so that a method is not scored on the voxels it
        could map alone).
    reposed_labels, true_labels : SimpleITK.Image, optional
        Bone label maps (deformed base labels, and the true labels of the pose); bone Dice is
        reported when both are given.
    skeleton : Skeleton, skeleton.json record or mapping of str to int, optional
        Names the bones of the label values (else bones are called ``label_<n>``); a
        ``skeleton.json`` record also gives joint centres when ``joint_centers`` is not given.
    body_threshold : float, optional
        Tissue threshold of the body masks, which are then not refined; by default both masks
        take the scan's :func:`volpipe.segment.tissue_threshold` and
        :func:`volpipe.segment.skin_level` (the skin half-way up the partial-volume ramp).
    joint_centers : ndarray of shape (N, 3), optional
        Joint centres in the scan's physical space (LPS mm) for the near-joint correlation.
    near_joint_mm : float
        Radius of the near-joint region.
    smoothing_mm : float
        Gaussian standard deviation of ``ncc_smoothed`` and ``ncc_smoothed_near_joints``.

    Returns
    -------
    dict
        ``ncc_smoothed`` (the whole field of view, after the Gaussian), ``ncc_body`` (raw, inside
        the scan's body), ``ncc_near_joints`` (raw, within ``near_joint_mm`` of a joint centre)
        and ``ncc_smoothed_near_joints`` (after the Gaussian, there) when centres are known,
        ``body_dice``, ``skin_distance_mm`` (symmetric mean distance between the two skin
        surfaces), ``valid_fraction``, and with labels ``bone_dice`` ({bone: Dice}) and
        ``bone_dice_mean``.
    """
    from volpipe.segment import body_mask, skin_level, tissue_threshold

    moved = _on_grid(reposed, scan, sitk.sitkLinear, "reposed image")
    scan_f = sitk.Cast(scan, sitk.sitkFloat32)
    a = sitk.GetArrayFromImage(sitk.Cast(moved, sitk.sitkFloat32))
    b = sitk.GetArrayFromImage(scan_f)
    ok = np.ones(b.shape, bool)
    if valid is not None:
        ok = sitk.GetArrayFromImage(_on_grid(valid, scan, sitk.sitkNearestNeighbor, "valid mask")) > 0
    a_s = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.Cast(moved, sitk.sitkFloat32),
                                                                 smoothing_mm))
    b_s = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(scan_f, smoothing_mm))
    # both masks at the scan's levels (tissue threshold and skin): voxels without a pre-image (0)
    # would skew the reposed volume's own levels
    level = tissue_threshold(scan) if body_threshold is None else float(body_threshold)
    skin = skin_level(scan) if body_threshold is None else None
    body_scan = sitk.GetArrayFromImage(body_mask(scan, threshold=level, skin_level=skin)) > 0
    body_moved = sitk.GetArrayFromImage(body_mask(moved, threshold=level, skin_level=skin)) > 0
    figures: dict[str, Any] = {
        "ncc_smoothed": ncc(a_s, b_s),
        "ncc_body": ncc(a, b, ok & body_scan),
        "body_dice": dice(body_moved, body_scan),
        "skin_distance_mm": mean_surface_distance(body_moved, body_scan, scan),
        "valid_fraction": float(ok.mean()),
    }
    centers = _joint_centers(joint_centers, skeleton)
    if centers is not None and len(centers):
        near = _near_points(scan, centers, near_joint_mm)
        figures["ncc_near_joints"] = ncc(a, b, ok & near)
        # the Gaussian runs over the whole field of view, the correlation only near the joints
        figures["ncc_smoothed_near_joints"] = ncc(a_s, b_s, near)
    if reposed_labels is not None and true_labels is not None:
        la = sitk.GetArrayFromImage(_on_grid(reposed_labels, scan, sitk.sitkNearestNeighbor,
                                             "reposed label map")).astype(np.int64)
        lb = sitk.GetArrayFromImage(_on_grid(true_labels, scan, sitk.sitkNearestNeighbor,
                                             "true label map")).astype(np.int64)
        names = _label_names(skeleton)
        values = sorted((set(np.unique(lb).tolist()) | set(np.unique(la).tolist())) - {0})
        per_bone = {names.get(v, f"label_{v}"): dice(la == v, lb == v) for v in values}
        figures["bone_dice"] = per_bone
        finite = [d for d in per_bone.values() if np.isfinite(d)]
        figures["bone_dice_mean"] = float(np.mean(finite)) if finite else float("nan")
    return figures


def ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Normalised cross-correlation of two arrays (over ``mask`` when given); NaN if undefined."""
    if mask is not None:
        a, b = a[mask], b[mask]
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.size < 2:
        return float("nan")
    da, db = a - a.mean(), b - b.mean()
    denom = np.sqrt(np.dot(da, da) * np.dot(db, db))
    return float(np.dot(da, db) / denom) if denom > 0 else float("nan")


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice overlap of two boolean arrays; NaN when both are empty."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    total = int(a.sum()) + int(b.sum())
    return float(2.0 * np.logical_and(a, b).sum() / total) if total else float("nan")


def mean_surface_distance(a: np.ndarray, b: np.ndarray, grid: sitk.Image) -> float:
    """Symmetric mean distance (mm) between the surfaces of two masks on the grid of ``grid``.

    The surface of a mask is its voxels with a face neighbour outside; the figure is the mean,
    over the surface voxels of both masks, of the distance to the other mask's surface.
    """
    sa, sb = _surface(a), _surface(b)
    if not sa.any() or not sb.any():
        return float("nan")
    da = _distance_to(sb, grid)
    db = _distance_to(sa, grid)
    return float((da[sa].sum() + db[sb].sum()) / (sa.sum() + sb.sum()))


# ----------------------------------------------------------------------------- helpers
def _on_grid(image: sitk.Image, grid: sitk.Image, interpolator: int, what: str) -> sitk.Image:
    if image.GetDimension() != 3:
        raise InputError(f"compare_to_scan: {what} must be 3-D")
    if same_geometry(image, grid):
        return image
    return sitk.Resample(image, grid, sitk.Transform(), interpolator, 0.0, image.GetPixelID())


def _surface(mask: np.ndarray) -> np.ndarray:
    import scipy.ndimage as ndi

    m = np.asarray(mask, bool)
    return m & ~ndi.binary_erosion(m, border_value=0)


def _distance_to(surface: np.ndarray, grid: sitk.Image) -> np.ndarray:
    img = sitk.GetImageFromArray(surface.astype(np.uint8))
    img.CopyInformation(grid)
    dist = sitk.SignedMaurerDistanceMap(img, insideIsPositive=False, squaredDistance=False,
                                        useImageSpacing=True)
    return np.abs(sitk.GetArrayFromImage(dist))


def _near_points(grid: sitk.Image, centers: np.ndarray, radius: float) -> np.ndarray:
    pts = grid_points(grid)
    near = np.zeros(pts.shape[:3], bool)
    for c in np.atleast_2d(centers):
        near |= np.sum((pts - c) ** 2, axis=-1) <= radius * radius
    return near


def _joint_centers(joint_centers: np.ndarray | None, skeleton: Any) -> np.ndarray | None:
    if joint_centers is not None:
        c = np.atleast_2d(np.asarray(joint_centers, dtype=float))
        if c.shape[-1] != 3 or not np.all(np.isfinite(c)):
            raise InputError("compare_to_scan: joint_centers must be finite points of shape (N, 3)")
        return c
    if isinstance(skeleton, Mapping) and isinstance(skeleton.get("joints"), list):
        return np.array([j["center"] for j in skeleton["joints"]], dtype=float).reshape(-1, 3)
    return None


def _label_names(skeleton: Any) -> dict[int, str]:
    if skeleton is None:
        return {}
    if hasattr(skeleton, "labels"):  # volpipe.skeleton.Skeleton
        return {int(v): str(k) for k, v in skeleton.labels.items()}
    if isinstance(skeleton, Mapping) and isinstance(skeleton.get("bones"), list):
        return {int(b["label"]): str(b["name"]) for b in skeleton["bones"]}
    if isinstance(skeleton, Mapping):
        return {int(v): str(k) for k, v in skeleton.items()}
    raise InputError("compare_to_scan: 'skeleton' must be a Skeleton, a skeleton.json record or "
                     "a mapping of bone name to label")
