"""Tests of volpipe.segment on small synthetic MRI-like volumes made in code."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import InputError
from volpipe.segment import body_mask
from volpipe.spatial import grid_points, rotation_matrix


# ----------------------------------------------------------------------------- synthetic data
def _grid(size=(40, 34, 30), spacing=(1.1, 0.9, 1.6), origin=(-12.0, 7.5, 30.0), seed=0):
    """An empty float32 image on an oblique, anisotropic grid with a non-zero origin."""
    rot = rotation_matrix(np.array([0.3, -0.5, 0.8]), np.deg2rad(23.0))
    img = sitk.Image([int(s) for s in size], sitk.sitkFloat32)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(tuple(rot.ravel()))
    return img


def _segment_distance(points, a, b):
    """Distance (mm) of points (..., 3) from the segment a-b."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[..., None] * ab), axis=-1)


def _scene(*, seed=0, gap_mm=4.0, size=(64, 56, 40), spacing=(0.7, 0.55, 0.9)):
    """A limb-like volume: soft tissue cylinder with two capsule bones (dark cortex, bright marrow).

    Returns (image, body_truth [z,y,x] bool, bone_truth [z,y,x] int (1, 2), capsules, geometry).
    """
    rng = np.random.default_rng(seed)
    ref = _grid(size=size, spacing=spacing, seed=seed)
    pts = grid_points(ref)
    # the limb's axis through the middle of the box, in physical space
    center = np.asarray(
        ref.TransformContinuousIndexToPhysicalPoint([(s - 1) / 2 for s in ref.GetSize()])
    )
    axis = np.asarray(ref.TransformContinuousIndexToPhysicalPoint([ref.GetSize()[0] - 1, 0, 0])) - \
        np.asarray(ref.TransformContinuousIndexToPhysicalPoint([0, 0, 0]))
    axis /= np.linalg.norm(axis)
    half = 0.5 * (ref.GetSize()[0] - 1) * ref.GetSpacing()[0]
    body = _segment_distance(pts, center - 0.7 * half * axis, center + 0.7 * half * axis) < 12.0
    r_bone, length = 5.0, 0.55 * half
    a1 = center - (gap_mm / 2 + length + r_bone) * axis
    b1 = center - (gap_mm / 2 + r_bone) * axis
    a2 = center + (gap_mm / 2 + r_bone) * axis
    b2 = center + (gap_mm / 2 + length + r_bone) * axis
    d1 = _segment_distance(pts, a1, b1)
    d2 = _segment_distance(pts, a2, b2)
    bones = np.zeros(body.shape, np.uint8)
    bones[d1 < r_bone] = 1
    bones[d2 < r_bone] = 2
    img = np.full(body.shape, 0.02, np.float32)
    soft = 0.55 + 0.05 * rng.standard_normal(body.shape)
    img[body] = soft[body]
    # a bright fat layer under the skin
    dist_body = _segment_distance(pts, center - 0.7 * half * axis, center + 0.7 * half * axis)
    img[body & (dist_body > 10.0)] = 0.85
    dmin = np.minimum(d1, d2)
    cortex = (bones > 0) & (dmin > r_bone - 1.6)
    marrow = (bones > 0) & ~cortex
    img[cortex] = 0.08
    img[marrow] = 0.85 + 0.06 * rng.standard_normal(int(marrow.sum()))
    img = np.abs(img + 0.04 * rng.standard_normal(img.shape)).astype(np.float32)
    image = sitk.GetImageFromArray(img)
    image.CopyInformation(ref)
    capsules = {"b1": (a1, b1), "b2": (a2, b2)}
    return image, body, bones, capsules


def _dice(a, b):
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return 2.0 * np.count_nonzero(a & b) / max(np.count_nonzero(a) + np.count_nonzero(b), 1)


# ----------------------------------------------------------------------------- body_mask
def test_body_mask_matches_truth_and_keeps_geometry():
    image, body, bones, _ = _scene(seed=1)
    mask = body_mask(image)
    assert mask.GetPixelID() == sitk.sitkUInt8
    assert mask.GetSize() == image.GetSize()
    assert np.allclose(mask.GetDirection(), image.GetDirection())
    assert np.allclose(mask.GetOrigin(), image.GetOrigin())
    m = sitk.GetArrayFromImage(mask).astype(bool)
    assert _dice(m, body) > 0.95
    # the dark cortex and everything inside the bones is inside the body
    assert m[bones > 0].mean() > 0.99


def test_body_mask_fills_dark_tissue_open_to_the_field_of_view():
    image, body, bones, _ = _scene(seed=2)
    arr = sitk.GetArrayFromImage(image)
    # a dark tube running through the body and out of the scan along one array axis
    zc, yc, xc = (np.array(arr.shape) // 2)
    arr = arr.copy()
    arr[:, yc - 2:yc + 2, xc - 2:xc + 2] = np.where(body[:, yc - 2:yc + 2, xc - 2:xc + 2], 0.03,
                                                   arr[:, yc - 2:yc + 2, xc - 2:xc + 2])
    dark = sitk.GetImageFromArray(arr)
    dark.CopyInformation(image)
    tube = np.zeros(arr.shape, bool)
    tube[:, yc - 2:yc + 2, xc - 2:xc + 2] = True
    tube &= body
    m = sitk.GetArrayFromImage(body_mask(dark)).astype(bool)
    assert m[tube].mean() > 0.95
    m3 = sitk.GetArrayFromImage(body_mask(dark, slice_axes=())).astype(bool)
    assert m3[tube].mean() < m[tube].mean()


def test_body_mask_keeps_only_the_largest_component_and_given_threshold():
    image, body, _, _ = _scene(seed=3)
    arr = sitk.GetArrayFromImage(image).copy()
    arr[1:3, 1:3, 1:3] = 0.9  # a bright speck far from the body
    img = sitk.GetImageFromArray(arr)
    img.CopyInformation(image)
    m = sitk.GetArrayFromImage(body_mask(img, threshold=0.3)).astype(bool)
    assert not m[1:3, 1:3, 1:3].any()
    assert _dice(m, body) > 0.95
    with pytest.raises(InputError, match="threshold"):
        body_mask(img, threshold=10.0)
