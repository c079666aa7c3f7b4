"""Agreement figures of a reposed volume with a scan."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.evaluate import compare_to_scan, dice, mean_surface_distance, ncc
from volpipe.io import InputError
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import grid_points, rotation_matrix

RNG = np.random.default_rng(3)


def _grid(size=(40, 36, 30), spacing=(0.5, 0.6, 0.8)) -> sitk.Image:
    img = sitk.Image(list(size), sitk.sitkFloat32)
    img.SetSpacing(spacing)
    img.SetOrigin((5.0, -3.0, 2.0))
    img.SetDirection(tuple(rotation_matrix([1.0, 1.0, 0.0], 0.4).ravel()))
    return img


def _image(grid: sitk.Image, array: np.ndarray) -> sitk.Image:
    img = sitk.GetImageFromArray(array.astype(np.float32))
    img.CopyInformation(grid)
    return img


def _ball(grid: sitk.Image, radius: float, center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    pts = grid_points(grid)
    c = pts.reshape(-1, 3).mean(axis=0) if center is None else center
    return np.linalg.norm(pts - c, axis=-1) <= radius, c


def _body(grid: sitk.Image, radius: float, noise: float = 3.0) -> sitk.Image:
    inside, _ = _ball(grid, radius)
    arr = np.where(inside, 100.0, 5.0) + RNG.normal(0, noise, inside.shape)
    return _image(grid, arr)


def test_identical_volumes_agree_perfectly():
    g = _grid()
    a = _body(g, 6.0)
    f = compare_to_scan(a, a)
    assert f["ncc_smoothed"] == pytest.approx(1.0)
    assert f["ncc_body"] == pytest.approx(1.0)
    assert f["body_dice"] == pytest.approx(1.0)
    assert f["skin_distance_mm"] == pytest.approx(0.0, abs=1e-6)
    assert all(isinstance(v, float) for v in f.values())


def test_voxels_without_pre_image_count_in_the_smoothed_correlation():
    """A hole (voxels without a pre-image, holding 0) costs ncc_smoothed, which covers the
    whole field of view, though the raw correlation over the valid voxels stays perfect: a
    method is not scored on the voxels it could map alone."""
    g = _grid()
    scan = _body(g, 7.0)
    arr = sitk.GetArrayFromImage(scan)
    hole, _ = _ball(g, 3.0)
    valid = _image(g, (~hole).astype(np.uint8))
    holed = compare_to_scan(_image(g, np.where(hole, 0.0, arr)), scan, valid=valid)
    assert holed["ncc_body"] == pytest.approx(1.0)
    assert holed["ncc_smoothed"] < 0.98
    assert holed["valid_fraction"] == pytest.approx(1.0 - hole.mean())
    assert compare_to_scan(scan, scan, valid=valid)["ncc_smoothed"] == pytest.approx(1.0)


def test_skin_distance_is_in_mm_for_concentric_balls():
    g = _grid()
    r1, r2 = 5.0, 7.5
    f = compare_to_scan(_body(g, r1), _body(g, r2))
    # the surfaces are 2.5 mm apart everywhere, up to the voxel discretisation of each surface
    assert f["skin_distance_mm"] == pytest.approx(r2 - r1, abs=0.45)
    vol1, vol2 = 4 / 3 * np.pi * r1**3, 4 / 3 * np.pi * r2**3
    assert f["body_dice"] == pytest.approx(2 * vol1 / (vol1 + vol2), abs=0.05)
    assert f["ncc_body"] < 0.9


def test_near_joint_correlation_only_looks_near_the_joints():
    g = _grid()
    base = sitk.GetArrayFromImage(_body(g, 8.0, noise=0.0))
    pts = grid_points(g)
    texture = 20 * np.sin(0.9 * pts[..., 0]) * np.cos(0.7 * pts[..., 1])
    scan = base + texture
    joint = pts[15, 18, 20]
    near, _ = _ball(g, 6.0, joint)
    moved = np.where(near, scan, base + RNG.normal(0, 20, base.shape))
    f = compare_to_scan(_image(g, moved), _image(g, scan), joint_centers=joint[None])
    assert f["ncc_near_joints"] == pytest.approx(1.0)
    assert f["ncc_body"] < 0.9
    assert "ncc_near_joints" not in compare_to_scan(_image(g, moved), _image(g, scan))


def test_smoothed_near_joint_correlation_counts_holes_there_and_nothing_far_away():
    g = _grid()
    pts = grid_points(g)
    scan = sitk.GetArrayFromImage(_body(g, 8.0, noise=0.0)) + 20 * np.sin(0.9 * pts[..., 0]) * np.cos(0.7 * pts[..., 1])
    joint = pts[15, 18, 20]
    far = np.linalg.norm(pts - joint, axis=-1) > 12.0  # 6 mm and six Gaussian sigmas away
    assert far.mean() > 0.2
    wrong_far = np.where(far, RNG.normal(0, 20, scan.shape), scan)
    f = compare_to_scan(_image(g, wrong_far), _image(g, scan), joint_centers=joint[None])
    assert f["ncc_smoothed_near_joints"] == pytest.approx(1.0, abs=1e-6)
    assert f["ncc_smoothed"] < 0.999  # the whole field of view sees the far errors
    hole, _ = _ball(g, 3.0, joint)
    holed = compare_to_scan(_image(g, np.where(hole, 0.0, scan)), _image(g, scan), joint_centers=joint[None],
                            valid=_image(g, (~hole).astype(np.uint8)))
    # a voxel without a pre-image is left out of the raw figure, but counts in the smoothed one
    assert holed["ncc_near_joints"] == pytest.approx(1.0)
    assert holed["ncc_smoothed_near_joints"] < 0.95
    assert "ncc_smoothed_near_joints" not in compare_to_scan(_image(g, scan), _image(g, scan))


def test_bone_dice_per_bone_against_known_overlap():
    g = _grid()
    true = np.zeros(sitk.GetArrayViewFromImage(g).shape, np.uint16)
    true[5:15, 5:15, 5:15] = 1
    true[18:26, 10:20, 10:30] = 2
    moved = np.zeros_like(true)
    moved[5:15, 5:15, 6:16] = 1  # shifted by one voxel: overlap 9/10
    moved[18:26, 10:20, 10:30] = 2
    skel = Skeleton((Bone("palm", 1), Bone("finger", 2, parent="palm")))
    body = _body(g, 9.0)
    lab = lambda a: _image(g, a.astype(np.float32))  # noqa: E731
    f = compare_to_scan(body, body, reposed_labels=sitk.Cast(lab(moved), sitk.sitkUInt16),
                        true_labels=sitk.Cast(lab(true), sitk.sitkUInt16), skeleton=skel)
    assert f["bone_dice"]["palm"] == pytest.approx(0.9)
    assert f["bone_dice"]["finger"] == pytest.approx(1.0)
    assert f["bone_dice_mean"] == pytest.approx(0.95)
    assert "bone_dice" not in compare_to_scan(body, body, reposed_labels=lab(moved))
    with pytest.raises(InputError, match="skeleton"):
        compare_to_scan(body, body, reposed_labels=lab(moved), true_labels=lab(true), skeleton=3)


def test_valid_mask_limits_the_correlation_and_grids_are_matched():
    g = _grid()
    scan = _body(g, 8.0)
    arr = sitk.GetArrayFromImage(scan)
    broken = arr.copy()
    broken[:, :, :10] = 0.0  # no pre-image there
    valid = np.ones(arr.shape, np.uint8)
    valid[:, :, :10] = 0
    v = sitk.GetImageFromArray(valid)
    v.CopyInformation(g)
    f = compare_to_scan(_image(g, broken), scan, valid=v)
    assert f["ncc_body"] == pytest.approx(1.0)
    assert f["valid_fraction"] == pytest.approx(valid.mean())
    # a reposed image on another grid is resampled onto the scan's grid first
    coarse = sitk.Resample(scan, _grid(size=(20, 18, 15), spacing=(1.0, 1.2, 1.6)), sitk.Transform(),
                           sitk.sitkLinear, 0.0)
    assert compare_to_scan(coarse, scan)["body_dice"] > 0.9


def test_helpers():
    a = RNG.normal(size=100)
    assert ncc(a, 3 * a + 1) == pytest.approx(1.0)
    assert ncc(a, -a) == pytest.approx(-1.0)
    assert np.isnan(ncc(np.ones(5), a[:5]))
    assert np.isnan(dice(np.zeros(4, bool), np.zeros(4, bool)))
    g = _grid()
    assert np.isnan(mean_surface_distance(np.zeros((30, 36, 40), bool), _ball(g, 5)[0], g))
