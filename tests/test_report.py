"""Tests of volpipe.report: every QC figure is a non-empty PNG of the requested size."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest
import SimpleITK as sitk
from scenes import on_grid

from volpipe.io import InputError
from volpipe.render import Camera
from volpipe.report import (
    difference_image,
    frame_montage,
    leave_one_out_chart,
    registration_overlay,
    segmentation_overlay,
    skeleton_overlay,
    weight_maps,
)
from volpipe.spatial import grid_points, rigid_matrix, rotation_matrix
from volpipe.weights import VoxelWeights

SHAPE = (24, 28, 32)  # (z, y, x)
CENTRES = {"palm": np.array([0.0, -4.0, 0.0]), "finger": np.array([0.0, 10.0, 0.0])}


def _grid() -> sitk.Image:
    image = sitk.Image([SHAPE[2], SHAPE[1], SHAPE[0]], sitk.sitkFloat32)
    image.SetSpacing((0.9, 1.0, 1.2))
    d = rotation_matrix(np.array([0.3, 0.2, 1.0]), np.radians(20.0))
    image.SetDirection(tuple(d.ravel()))
    image.SetOrigin(tuple(-(d @ ((np.array(image.GetSize()) - 1) / 2 * image.GetSpacing()))))
    return image


def _scene():
    grid = _grid()
    pts = grid_points(grid)
    body = np.linalg.norm(pts / [10.0, 14.0, 8.0], axis=-1) < 1.0
    labels = np.zeros(SHAPE, dtype=np.uint8)
    for value, c in enumerate(CENTRES.values(), start=1):
        labels[np.linalg.norm(pts - c, axis=-1) < 3.5] = value
    rng = np.random.default_rng(0)
    values = 40.0 * body + 60.0 * (labels > 0) + rng.normal(0, 2.0, SHAPE)
    return grid, on_grid(values.astype(np.float32), grid), on_grid(labels, grid)


def _check_png(path, size):
    img = iio.imread(path)
    assert img.shape[:2] == size
    assert img.dtype == np.uint8 and img[..., :3].std() > 5.0  # drawn, not blank


def test_segmentation_overlay(tmp_path):
    _, image, labels = _scene()
    out = segmentation_overlay(image, labels, tmp_path / "seg.png", names={1: "palm", 2: "finger"},
                               size=(300, 900))
    _check_png(out, (300, 900))
    with pytest.raises(InputError, match="same|share"):
        segmentation_overlay(image, sitk.Image([4, 4, 4], sitk.sitkUInt8), tmp_path / "x.png")


def test_registration_overlay_after_is_greyer_than_before(tmp_path):
    grid, base, labels = _scene()
    motion = rigid_matrix(rotation_matrix(np.array([0.0, 0.0, 1.0]), np.radians(12.0)),
                          np.array([3.0, -2.0, 1.0]))
    # the pose scan: base content moved by ``motion`` (pose = base sampled at motion^-1)
    pose = sitk.Resample(base, grid, _inverse_tx(motion), sitk.sitkLinear, 0.0)
    size = (400, 600)
    out = registration_overlay(base, pose, tmp_path / "reg.png", matrix=motion, size=size)
    _check_png(out, size)
    img = iio.imread(out)[..., :3].astype(float)
    mismatch = np.abs(img[..., 0] - img[..., 1])  # magenta vs green
    top, bottom = mismatch[: size[0] // 2].mean(), mismatch[size[0] // 2:].mean()
    assert bottom < 0.7 * top
    per_bone = registration_overlay(base, pose, tmp_path / "reg2.png", size=size,
                                    transforms={"palm": motion, "finger": motion}, labels=labels,
                                    bone_labels={"palm": 1, "finger": 2})
    _check_png(per_bone, size)
    with pytest.raises(InputError, match="matrix or per-bone"):
        registration_overlay(base, pose, tmp_path / "x.png")


def _inverse_tx(matrix):
    from volpipe.spatial import invert_rigid, sitk_from_matrix

    return sitk_from_matrix(invert_rigid(matrix))


def test_skeleton_overlay(tmp_path):
    _, image, _ = _scene()
    skeleton = {"joints": [
        {"name": "wrist", "parent": "arm", "child": "palm", "center": [0.0, -12.0, 0.0],
         "frame": {"flexion": [1.0, 0.0, 0.0]}},
        {"name": "knuckle", "parent": "palm", "child": "finger", "center": [0.0, 4.0, 0.0],
         "frame": {"flexion": [1.0, 0.0, 0.0]}},
    ]}
    cam = Camera(base_direction=(0.0, 0.0, 1.0), view_up=(0.0, 1.0, 0.0))
    out = skeleton_overlay(image, skeleton, tmp_path / "skel.png", camera=cam, size=(256, 192))
    _check_png(out, (256, 192))
    img = iio.imread(out)[..., :3].astype(int)
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.any()  # joint markers drawn


def test_weight_maps(tmp_path):
    grid, image, labels = _scene()
    lab = sitk.GetArrayFromImage(labels)
    pts = grid_points(grid)
    d = np.stack([np.linalg.norm(pts - c, axis=-1) for c in CENTRES.values()], axis=-1)
    w = np.exp(-d / 5.0)
    w /= w.sum(axis=-1, keepdims=True)
    w[lab == 1], w[lab == 2] = [1.0, 0.0], [0.0, 1.0]
    order = np.argsort(-w, axis=-1)
    weights = VoxelWeights(indices=order.astype(np.uint8),
                           weights=np.take_along_axis(w, order, axis=-1).astype(np.float32),
                           bones=["palm", "finger"], geometry={})
    out = weight_maps(image, weights, tmp_path / "w.png", size=(300, 700))
    _check_png(out, (300, 700))
    with pytest.raises(InputError, match="unknown bone"):
        weight_maps(image, weights, tmp_path / "x.png", bones=["thumb"])


def test_difference_image(tmp_path):
    grid, image, _ = _scene()
    shifted = sitk.Resample(image, grid, sitk.TranslationTransform(3, (1.0, 0.0, 0.0)),
                            sitk.sitkLinear, 0.0)
    out = difference_image(shifted, image, tmp_path / "d.png", size=(600, 600),
                           figures={"ncc": 0.93, "dice": {"palm": 0.9}, "mae": 1.5})
    _check_png(out, (600, 600))


def _yellow(path) -> int:
    """Pixels of the outline colour of the voxels without a pre-image (about #ffd400)."""
    rgb = iio.imread(path)[..., :3].astype(int)
    return int(np.sum((rgb[..., 0] > 200) & (rgb[..., 1] > 150) & (rgb[..., 2] < 110)))


def test_difference_image_outlines_the_voxels_without_a_pre_image(tmp_path):
    grid, image, _ = _scene()
    valid = np.ones(SHAPE, np.uint8)
    valid[:, : SHAPE[1] // 3] = 0  # a slab that the axial and sagittal slices cross
    plain = difference_image(image, image, tmp_path / "plain.png", size=(600, 600))
    outlined = difference_image(image, image, tmp_path / "mask.png", size=(600, 600), valid=on_grid(valid, grid))
    assert _yellow(plain) == 0 and _yellow(outlined) > 50
    # a mask with every voxel valid draws no outline
    assert _yellow(difference_image(image, image, tmp_path / "full.png", size=(600, 600),
                                    valid=on_grid(np.ones(SHAPE, np.uint8), grid))) == 0
    with pytest.raises(InputError, match="valid mask.*not on the reposed volume's grid"):
        difference_image(image, image, tmp_path / "x.png", valid=sitk.Image([4, 4, 4], sitk.sitkUInt8))


def test_frame_montage(tmp_path):
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, size=(40, 50, 3), dtype=np.uint8) for _ in range(11)]
    out = frame_montage(frames, tmp_path / "m.png", n=6, columns=3, size=(300, 450))
    _check_png(out, (300, 450))
    with pytest.raises(InputError, match="no frames"):
        frame_montage([], tmp_path / "e.png")
    with pytest.raises(InputError, match="at least 50"):
        frame_montage(frames, tmp_path / "e.png", size=(10, 10))


def _loo_record(*, truth: bool = True) -> dict:
    def figures(ncc: float) -> dict:
        out = {"ncc_smoothed": ncc, "ncc_smoothed_near_joints": ncc - 0.05, "skin_distance_mm": 1.0 - ncc}
        return out | ({"bone_dice_mean": ncc - 0.08} if truth else {})

    poses = {}
    for k, ncc in enumerate((0.99, 0.98, 0.97), start=1):
        poses[f"pose{k}"] = {
            "figures": {"all_angles": figures(ncc - 0.002), "within_limits": figures(ncc - 0.04 * (k == 2)),
                        "registered": figures(ncc)},
            "centroid_error_mm": {row: {"mean": 0.1 * k, "max": 0.3 * k, "bone": "finger"}
                                  for row in ("all_angles", "within_limits")},
            "angles_beyond_limits_deg": {"finger_joint": {"flexion": 12.5}} if k == 2 else {},
        }
    return {"poses": poses, "skipped": {"pose4": "bones without a registration that passed its checks: ['finger']"}}


def test_leave_one_out_chart(tmp_path):
    """Drawn with and without true labels, and for a subject none of whose poses could be left out;
    a record without a row's figures is refused with the file named."""
    _check_png(leave_one_out_chart(_loo_record(), tmp_path / "loo.png", size=(500, 1100)), (500, 1100))
    _check_png(leave_one_out_chart(_loo_record(truth=False), tmp_path / "no-truth.png", size=(500, 1100)),
               (500, 1100))
    empty = leave_one_out_chart({"poses": {}, "skipped": {"pose1": "no other pose to fit the joints from"}},
                                tmp_path / "empty.png", size=(300, 600))
    assert iio.imread(empty).shape[:2] == (300, 600)
    broken = _loo_record()
    del broken["poses"]["pose1"]["figures"]["within_limits"]
    with pytest.raises(InputError, match=r"broken\.png.*pose1.*within_limits"):
        leave_one_out_chart(broken, tmp_path / "broken.png")
    assert not (tmp_path / "broken.png").exists()
