"""Tests of volpipe.segment on small synthetic MRI-like volumes made in code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage as ndi

from volpipe.io import InputError, read_image, write_image, write_markups
from volpipe.segment import (
    BACKGROUND,
    air_level,
    body_mask,
    import_label_map,
    read_seeds,
    segment_bones,
)
from volpipe.skeleton import Bone, Skeleton, read_skeleton
from volpipe.spatial import (
    grid_points,
    physical_to_continuous_index,
    rotation_matrix,
    voxel_points,
)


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


def test_air_level_is_the_median_outside_the_body_whatever_the_intensity_scale():
    image, body, _, _ = _scene(seed=4)
    arr = sitk.GetArrayFromImage(image)
    truth = float(np.median(arr[~body]))  # |0.02 + noise|: the level of a magnitude image's air
    assert air_level(image) == pytest.approx(truth, abs=0.005)
    ct = sitk.GetImageFromArray((arr * 2000.0 - 1000.0).astype(np.float32))  # air near -1000, as in CT
    ct.CopyInformation(image)
    assert air_level(ct) == pytest.approx(truth * 2000.0 - 1000.0, abs=10.0)
    other = sitk.Image([4, 4, 4], sitk.sitkUInt8)
    with pytest.raises(InputError, match="air_level: the body mask is not on the image's grid"):
        air_level(image, other)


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


# ----------------------------------------------------------------------------- segment_bones
SKELETON = Skeleton((Bone("proximal", 1, None), Bone("distal", 2, "proximal")), source="test")


def _seeded_scene(seed=0, **kw):
    """The two-capsule scene with three seeds along each bone axis and six background seeds."""
    image, body, bones, capsules = _scene(seed=seed, **kw)
    seeds = {
        name: np.array([a + (b - a) * t for t in (0.2, 0.5, 0.8)])
        for name, (a, b) in zip(("proximal", "distal"), capsules.values(), strict=True)
    }
    rng = np.random.default_rng(seed)
    far = ndi.distance_transform_edt(bones == 0, sampling=image.GetSpacing()[::-1]) > 3.0
    pick = np.argwhere(body & far)
    pick = pick[rng.choice(len(pick), 6, replace=False)]
    mask = np.zeros(body.shape, bool)
    mask[tuple(pick.T)] = True
    seeds[BACKGROUND] = voxel_points(image, mask)
    return image, bones, seeds


@pytest.mark.parametrize("method", ["graphcut", "threshold"])
@pytest.mark.parametrize("gap_mm", [3.0, 0.0])
def test_segment_bones_recovers_capsules_on_an_oblique_grid(method, gap_mm):
    image, truth, seeds = _seeded_scene(seed=4, gap_mm=gap_mm)
    labels = segment_bones(image, SKELETON, seeds, method=method)
    assert labels.GetPixelID() == sitk.sitkUInt8
    assert labels.GetSize() == image.GetSize()
    assert np.allclose(labels.GetDirection(), image.GetDirection())
    assert np.allclose(labels.GetOrigin(), image.GetOrigin())
    arr = sitk.GetArrayFromImage(labels)
    assert set(np.unique(arr)) <= {0, 1, 2}
    for value in (1, 2):
        assert _dice(arr == value, truth == value) > 0.95
        assert ndi.label(arr == value)[1] == 1  # one bone, one component


def test_segment_bones_does_not_mutate_its_inputs():
    image, _, seeds = _seeded_scene(seed=5)
    before = sitk.GetArrayFromImage(image).copy()
    copies = {k: v.copy() for k, v in seeds.items()}
    segment_bones(image, SKELETON, seeds)
    assert np.array_equal(sitk.GetArrayFromImage(image), before)
    assert all(np.array_equal(seeds[k], copies[k]) for k in seeds)


def test_segment_bones_rejects_bad_seeds_and_methods():
    image, _, seeds = _seeded_scene(seed=6)
    with pytest.raises(InputError, match="distal"):
        segment_bones(image, SKELETON, {k: v for k, v in seeds.items() if k != "distal"})
    with pytest.raises(InputError, match="thumb"):
        segment_bones(image, SKELETON, {**seeds, "thumb": seeds["distal"]})
    far = seeds["distal"] + 1000.0
    with pytest.raises(InputError, match="outside the image"):
        segment_bones(image, SKELETON, {**seeds, "distal": far})
    with pytest.raises(InputError, match="method"):
        segment_bones(image, SKELETON, seeds, method="magic")
    corner = np.array([image.TransformIndexToPhysicalPoint((1, 1, 1))])  # in the air
    with pytest.raises(InputError, match="outside the body"):
        segment_bones(image, SKELETON, {**seeds, "distal": np.vstack([seeds["distal"], corner])})


# ----------------------------------------------------------------------------- read_seeds
def test_read_seeds_round_trip_and_errors(tmp_path):
    image, _, seeds = _seeded_scene(seed=7)
    path = write_markups(seeds, tmp_path / "seeds.mrk.json")
    back = read_seeds(path, SKELETON, image=image)
    assert set(back) == set(seeds)
    for k in seeds:
        assert np.allclose(back[k], seeds[k], atol=1e-6)
    bad = write_markups({**seeds, "elbow": seeds["distal"]}, tmp_path / "bad.mrk.json")
    with pytest.raises(InputError, match=r"bad\.mrk\.json.*elbow"):
        read_seeds(bad, SKELETON)
    none = write_markups({k: v for k, v in seeds.items() if k != "proximal"}, tmp_path / "n.mrk.json")
    with pytest.raises(InputError, match=r"n\.mrk\.json.*proximal"):
        read_seeds(none, SKELETON)
    out = write_markups({**seeds, "distal": seeds["distal"] + 500.0}, tmp_path / "o.mrk.json")
    read_seeds(out, SKELETON)  # without an image, positions are not checked
    with pytest.raises(InputError, match=r"o\.mrk\.json.*outside"):
        read_seeds(out, SKELETON, image=image)


# ----------------------------------------------------------------------------- import_label_map
def _label_truth():
    image, _, truth, _ = _scene(seed=8)
    labels = sitk.GetImageFromArray(truth.astype(np.uint8))
    labels.CopyInformation(image)
    return image, labels, truth


def test_import_label_map_on_the_same_grid_is_exact(tmp_path):
    image, labels, truth = _label_truth()
    path = write_image(labels, tmp_path / "labels.nii.gz")
    out, messages = import_label_map(path, image, SKELETON)
    assert messages == []
    assert np.array_equal(sitk.GetArrayFromImage(out), truth)
    assert np.allclose(out.GetDirection(), image.GetDirection(), atol=1e-6)


def test_import_label_map_resamples_another_grid_by_nearest_neighbour(tmp_path):
    image, labels, truth = _label_truth()
    # the same labels on a finer, axis-aligned grid covering the reference
    fine = sitk.Image([96, 96, 96], sitk.sitkUInt8)
    fine.SetSpacing((0.5, 0.5, 0.5))
    centre = np.asarray(image.TransformContinuousIndexToPhysicalPoint(
        [(s - 1) / 2 for s in image.GetSize()]))
    fine.SetOrigin(tuple(centre - 0.5 * 95 * 0.5))
    fine = sitk.Resample(labels, fine, sitk.Transform(), sitk.sitkNearestNeighbor, 0)
    path = write_image(sitk.Cast(fine, sitk.sitkUInt16), tmp_path / "fine.nrrd")
    out, messages = import_label_map(path, image, SKELETON)
    assert len(messages) == 1 and "resampled" in messages[0] and "fine.nrrd" in messages[0]
    arr = sitk.GetArrayFromImage(out)
    assert set(np.unique(arr)) <= {0, 1, 2}  # nearest neighbour invents no label
    for value in (1, 2):
        covered = truth == value
        assert _dice(arr == value, covered) > 0.85


def test_import_label_map_errors_name_the_file_and_problem(tmp_path):
    image, labels, truth = _label_truth()
    arr = truth.astype(np.float32)
    arr[arr == 2] = 1.5
    f = sitk.GetImageFromArray(arr)
    f.CopyInformation(image)
    with pytest.raises(InputError, match=r"float\.nii\.gz.*non-integer"):
        import_label_map(write_image(f, tmp_path / "float.nii.gz"), image, SKELETON)
    extra = truth.astype(np.uint8).copy()
    extra[0, 0, :3] = 9
    e = sitk.GetImageFromArray(extra)
    e.CopyInformation(image)
    with pytest.raises(InputError, match=r"extra\.nii\.gz.*\[9\]"):
        import_label_map(write_image(e, tmp_path / "extra.nii.gz"), image, SKELETON)
    missing = np.where(truth == 2, 0, truth).astype(np.uint8)
    m = sitk.GetImageFromArray(missing)
    m.CopyInformation(image)
    with pytest.raises(InputError, match=r"missing\.nii\.gz.*distal"):
        import_label_map(write_image(m, tmp_path / "missing.nii.gz"), image, SKELETON)
    away = sitk.Image(labels)
    away.SetOrigin(tuple(np.asarray(image.GetOrigin()) + 1000.0))
    with pytest.raises(InputError, match=r"away\.nii\.gz.*overlap"):
        import_label_map(write_image(away, tmp_path / "away.nii.gz"), image, SKELETON)


# ----------------------------------------------------------------------------- the phantom
def test_segment_bones_on_the_small_phantom_reaches_dice_090_for_every_bone():
    phantom_module = pytest.importorskip("volpipe.phantom")
    ph = phantom_module.make_phantom("small", seed=0, n_poses=2)
    base = ph.base_pose
    labels = sitk.GetArrayFromImage(segment_bones(ph.images[base], ph.skeleton, ph.seeds))
    truth = sitk.GetArrayFromImage(ph.labels[base])
    dice = {n: _dice(labels == v, truth == v) for n, v in ph.skeleton.labels.items()}
    assert min(dice.values()) >= 0.90, dice


@pytest.mark.parametrize("voxel_scale", [1.25, 1.5])
def test_segment_bones_keeps_its_accuracy_on_coarser_voxels(voxel_scale):
    # voxels up to 1.17 x 1.17 x 1.5 mm: the 0.7 mm cortex is thinner than a voxel, so its shell
    # has gaps (a gap beside the bright interior is not the layer inside the shell), and the
    # seeds' training balls reach past the marrow of the small bones
    phantom_module = pytest.importorskip("volpipe.phantom")
    ph = phantom_module.make_phantom("small", seed=0, n_poses=2, voxel_scale=voxel_scale)
    base = ph.base_pose
    labels = sitk.GetArrayFromImage(segment_bones(ph.images[base], ph.skeleton, ph.seeds))
    truth = sitk.GetArrayFromImage(ph.labels[base])
    dice = {n: _dice(labels == v, truth == v) for n, v in ph.skeleton.labels.items()}
    assert np.mean(list(dice.values())) >= 0.92 and min(dice.values()) >= 0.85, dice


# ----------------------------------------------------------------------------- the real knee
KNEE = Path(__file__).resolve().parents[2] / "shared" / "data" / "knee-mri-2poses"
FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.mark.skipif(not (KNEE / "dataT.nii.gz").exists(), reason="real knee MRI not available")
def test_segment_bones_gives_three_plausible_bones_on_the_real_knee():
    image = read_image(KNEE / "dataT.nii.gz")
    skeleton = read_skeleton(FIXTURES / "knee-skeleton.yaml")
    seeds = read_seeds(FIXTURES / "knee-seeds.mrk.json", skeleton, image=image)
    labels = segment_bones(image, skeleton, seeds)
    arr = sitk.GetArrayFromImage(labels)
    voxel = float(np.prod(image.GetSpacing()))
    body = sitk.GetArrayFromImage(body_mask(image)).astype(bool)
    volume, centroid = {}, {}
    for name, value in skeleton.labels.items():
        mask = arr == value
        assert ndi.label(mask)[1] == 1, f"{name} is not one connected component"
        assert mask[body].sum() == mask.sum()
        idx = np.rint(physical_to_continuous_index(image, seeds[name])).astype(int)
        assert np.all(arr[idx[:, 2], idx[:, 1], idx[:, 0]] == value), f"{name} misses a seed"
        volume[name] = mask.sum() * voxel
        centroid[name] = voxel_points(image, mask).mean(axis=0)
    idx = np.rint(physical_to_continuous_index(image, seeds[BACKGROUND])).astype(int)
    assert np.all(arr[idx[:, 2], idx[:, 1], idx[:, 0]] == 0)
    body_volume = body.sum() * voxel
    for name in ("femur", "tibia"):
        assert 0.03 * body_volume < volume[name] < 0.3 * body_volume, (name, volume, body_volume)
    assert 500.0 < volume["patella"] < min(volume["femur"], volume["tibia"]) / 3
    # LPS: +z is superior; the femur lies above the tibia
    assert centroid["femur"][2] > centroid["tibia"][2] + 20.0
    # the patella rides on the femur, not on the tibia
    patella = voxel_points(image, arr == 3)
    femur = voxel_points(image, arr == 1)[::7]
    tibia = voxel_points(image, arr == 2)[::7]
    c = patella.mean(axis=0)
    assert np.min(np.linalg.norm(femur - c, axis=1)) < np.min(np.linalg.norm(tibia - c, axis=1))


def test_body_mask_matches_the_phantom_body():
    phantom_module = pytest.importorskip("volpipe.phantom")
    ph = phantom_module.make_phantom("small", seed=1, n_poses=2, snr=10.0)
    base = ph.base_pose
    mask = sitk.GetArrayFromImage(body_mask(ph.images[base])).astype(bool)
    truth = sitk.GetArrayFromImage(ph.body[base]).astype(bool)
    assert _dice(mask, truth) > 0.97
    assert mask[sitk.GetArrayFromImage(ph.labels[base]) > 0].all()
