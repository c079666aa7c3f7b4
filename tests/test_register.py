"""Tests of volpipe.register on small synthetic two-bone volumes made in code.

The scene: an oblique, anisotropic grid with a non-zero origin; a parent capsule bone and a child
capsule bone (each with an off-axis knob, a dark cortex and marrow textured in the bone's own
frame), each wrapped in soft tissue that moves with it; the child rotates about the centre of the
parent's distal end (the joint), the parent moves rigidly; blur, then Gaussian noise.  The images
are rendered analytically from the true transforms, never resampled.
"""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import InputError, read_json, write_json
from volpipe.register import (
    BoneRegistration,
    check_anatomy,
    dilate_mask,
    joint_pivot,
    nearest_bone,
    region_similarity,
    register_bone,
    register_pose,
    registration_record,
)
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import (
    apply_matrix,
    grid_points,
    invert_rigid,
    rigid_matrix,
    rotation_matrix,
    voxel_points,
)

SKELETON = Skeleton((Bone("root", 1), Bone("child", 2, "root", "knuckle")))
DILATE_MM = 2.5  # each bone's region: its label dilated by this much (register_pose's default)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _texture(p, k):
    rng = np.random.default_rng(100 + k)
    out = np.zeros(p.shape[:-1])
    for _ in range(6):
        w = rng.normal(size=3)
        w *= rng.uniform(0.5, 1.2) / np.linalg.norm(w)
        out += np.sin(p @ w + rng.uniform(0, 2 * np.pi))
    return out / 6


def _scene(flex_deg, *, seed=0, noise=0.03, dislocate_mm=0.0):
    ref = sitk.Image([60, 56, 44], sitk.sitkFloat32)
    ref.SetSpacing((0.8, 0.9, 1.2))
    ref.SetOrigin((-21.0, 12.0, 5.0))
    ref.SetDirection(tuple(rotation_matrix(np.array([0.3, -0.5, 0.8]), np.deg2rad(23.0)).ravel()))
    pts = grid_points(ref)
    c = pts.reshape(-1, 3).mean(axis=0)
    d = rotation_matrix(np.array([0.2, 1.0, 0.1]), 0.4) @ np.array([0.0, 0.0, 1.0])
    joint = c - 2.0 * d
    caps = [(joint - 18.0 * d, joint, 4.0), (joint + 8.5 * d, joint + 20.0 * d, 3.5)]
    flex_axis = _unit(np.cross(d, [1.0, 0.0, 0.0]))
    root = rigid_matrix(rotation_matrix(_unit([0.1, 0.3, 1.0]), np.deg2rad(6.0)),
                        np.array([1.5, -2.0, 1.0]), center=joint - 9.0 * d)
    rel = rigid_matrix(rotation_matrix(flex_axis, np.deg2rad(flex_deg)), dislocate_mm * flex_axis,
                       center=joint)
    truth = {"root": root, "child": root @ rel}
    rng = np.random.default_rng(seed)

    def render(motions):
        local = [apply_matrix(invert_rigid(m), pts) for m in motions]
        flesh = np.zeros(pts.shape[:-1])
        for q, (a, b, r) in zip(local, caps, strict=True):
            flesh = np.maximum(flesh, np.clip((r + 6.0 - _segment_distance(q, a, b)) / 0.8 + 0.5, 0, 1))
        img = 0.4 * flesh
        lab = np.zeros(pts.shape[:-1], np.uint8)
        for k, (q, (a, b, r)) in enumerate(zip(local, caps, strict=True)):
            knob = 0.5 * (a + b) + 0.8 * r * _unit(np.cross(b - a, [0.3, 1.0, 0.2]))
            dist = np.minimum(_segment_distance(q, a, b), np.linalg.norm(q - knob, axis=-1) + 0.3 * r)
            occ = np.clip((r - dist) / 0.8 + 0.5, 0, 1)
            marrow = np.clip((r - 1.0 - dist) / 0.8 + 0.5, 0, 1)
            img = img * (1 - occ) + marrow * (0.75 + 0.2 * _texture(q, k)) + (occ - marrow) * 0.1
            lab[dist < r] = k + 1
        out = sitk.GetImageFromArray(img.astype(np.float32))
        out.CopyInformation(ref)
        out = sitk.SmoothingRecursiveGaussian(out, 0.7)
        arr = sitk.GetArrayFromImage(out) + rng.normal(0.0, noise, img.shape).astype(np.float32)
        image = sitk.GetImageFromArray(arr)
        image.CopyInformation(ref)
        labels = sitk.GetImageFromArray(lab)
        labels.CopyInformation(ref)
        return image, labels

    base, labels = render([np.eye(4), np.eye(4)])
    pose, _ = render([truth["root"], truth["child"]])
    return base, pose, labels, truth, joint


def _errors(base, labels, label, estimate, truth):
    """Mean and max distance (voxels) between estimated and true positions of the bone's voxels."""
    pts = voxel_points(base, sitk.GetArrayFromImage(labels) == label)
    err = np.linalg.norm(apply_matrix(estimate, pts) - apply_matrix(truth, pts), axis=1)
    err /= np.mean(base.GetSpacing())
    return float(err.mean()), float(err.max())


@pytest.fixture(scope="module")
def flexed():
    base, pose, labels, truth, joint = _scene(75.0)
    results = register_pose(base, pose, labels, SKELETON, dilate_mm=DILATE_MM, threads=1)
    return base, pose, labels, truth, joint, results


# ----------------------------------------------------------------------------- whole pose
def test_register_pose_recovers_both_bones_at_75_degrees(flexed):
    base, _, labels, truth, _, results = flexed
    assert list(results) == ["root", "child"]
    for name, label in (("root", 1), ("child", 2)):
        res = results[name]
        assert isinstance(res, BoneRegistration)
        assert res.ok, res.reason
        mean, worst = _errors(base, labels, label, res.matrix, truth[name])
        assert mean <= 0.3 and worst <= 0.6, (name, mean, worst)
        assert res.metric < res.initial_metric
        assert res.ncc > 0.9
        np.testing.assert_allclose(res.matrix[3], [0, 0, 0, 1])
        np.testing.assert_allclose(res.matrix[:3, :3] @ res.matrix[:3, :3].T, np.eye(3), atol=1e-9)


def test_registration_raises_ncc_over_the_unregistered_state(flexed):
    base, pose, labels, _, _, results = flexed
    lab = sitk.GetArrayFromImage(labels)
    # the bone's region: its label dilated, less the voxels nearer to the other bone
    mask = (dilate_mask(lab == 2, base.GetSpacing(), DILATE_MM)
            & (nearest_bone(lab, base.GetSpacing(), margin_mm=DILATE_MM + 0.5) == 2))
    before = region_similarity(base, pose, mask)
    after = region_similarity(base, pose, mask, results["child"].matrix)
    assert after["ncc"] > before["ncc"] + 0.5
    assert after["msd"] == pytest.approx(results["child"].metric, rel=1e-6)


def test_registration_record_is_json_ready(flexed, tmp_path):
    *_, results = flexed
    rec = registration_record(results, base_pose="rest", pose="fist")
    path = write_json(rec, tmp_path / "reg.json")
    back = read_json(path)
    assert back["space"] == "LPS-mm" and back["base_pose"] == "rest" and back["pose"] == "fist"
    assert set(back["bones"]) == {"root", "child"}
    for name, entry in back["bones"].items():
        assert {"matrix", "metric", "initial_metric", "ok", "reason"} <= set(entry)
        np.testing.assert_allclose(entry["matrix"], results[name].matrix, atol=1e-8)


def test_joint_pivot_finds_the_articular_head_centre(flexed):
    _, _, labels, _, joint, _ = flexed
    assert np.linalg.norm(joint_pivot(labels, 1, 2) - joint) < 1.0


# ----------------------------------------------------------------------------- anatomical check
def test_anatomical_check_passes_the_true_and_registered_transforms(flexed):
    base, _, labels, truth, _, results = flexed
    assert check_anatomy(labels, SKELETON, truth) == {"root": "", "child": ""}
    assert check_anatomy(labels, SKELETON, {n: r.matrix for n, r in results.items()}) == {
        "root": "", "child": ""}
    for res in results.values():
        assert res.details["overlap"] <= 0.1
    assert results["child"].details["dislocation_mm"] < 0.5 * results["child"].details["dislocation_limit_mm"]


def test_anatomical_check_flags_a_bone_moved_into_its_parent_or_off_its_joint(flexed):
    base, _, labels, truth, joint, _ = flexed
    lab = sitk.GetArrayFromImage(labels)
    into_parent = truth["root"] @ rigid_matrix(np.eye(3), voxel_points(base, lab == 1).mean(axis=0)
                                               - voxel_points(base, lab == 2).mean(axis=0))
    reasons = check_anatomy(labels, SKELETON, {"root": truth["root"], "child": into_parent})
    assert reasons["root"] == "" and "dislocates" in reasons["child"]
    # a small slip along the bone (the joint gap opens by 2 voxels) is still anatomical ...
    axis = joint - voxel_points(base, lab == 2).mean(axis=0)
    axis /= np.linalg.norm(axis)
    slip = truth["child"] @ rigid_matrix(np.eye(3), -1.5 * axis)
    assert check_anatomy(labels, SKELETON, {"root": truth["root"], "child": slip})["child"] == ""
    # ... pushed into the parent it is not; far off the joint neither
    for shift, word in ((8.0, "inside 'root'"), (-12.0, "dislocates")):
        moved = truth["child"] @ rigid_matrix(np.eye(3), shift * axis)
        reason = check_anatomy(labels, SKELETON, {"root": truth["root"], "child": moved},
                               max_dislocation=10.0 if shift > 0 else 1.0)["child"]
        assert word in reason, (shift, reason)
    with pytest.raises(InputError, match="child"):
        check_anatomy(labels, SKELETON, {"root": truth["root"]})


def test_register_pose_flags_a_dislocated_joint_and_passes_the_parent():
    """A pose whose child left its joint by 10 mm: whatever the registration finds for the child
    (the displaced bone, or something near the joint), it must not pass the check."""
    base, pose, labels, truth, _ = _scene(30.0, seed=4, dislocate_mm=10.0)
    results = register_pose(base, pose, labels, SKELETON, threads=1)
    assert results["root"].ok, results["root"].reason
    assert not results["child"].ok
    assert results["child"].reason
    rec = registration_record(results, base_pose="a", pose="b")
    assert rec["bones"]["child"]["ok"] is False and rec["bones"]["child"]["reason"]


# ----------------------------------------------------------------------------- one bone
def test_register_bone_from_a_perturbed_start_is_accurate_and_reproducible():
    base, pose, labels, truth, _ = _scene(20.0, seed=3)
    lab = sitk.GetArrayFromImage(labels)
    mask = dilate_mask(lab == 1, base.GetSpacing(), 1.5)
    centre = voxel_points(base, lab == 1).mean(axis=0)
    start = rigid_matrix(rotation_matrix(_unit([1.0, -1.0, 0.5]), np.deg2rad(4.0)),
                         np.array([1.0, 0.8, -0.7]), center=centre) @ truth["root"]
    a = register_bone(base, pose, mask, initial=start, center=centre, threads=1)
    b = register_bone(base, pose, mask, initial=start, center=centre, threads=1)
    assert a.ok, a.reason
    mean, worst = _errors(base, labels, 1, a.matrix, truth["root"])
    assert mean <= 0.3 and worst <= 0.6
    np.testing.assert_array_equal(a.matrix, b.matrix)  # fixed seed, pinned threads
    assert a.iterations > 0 and a.seconds > 0


@pytest.mark.parametrize("seed", [1, 2, 5])
def test_a_registration_started_at_the_true_transform_passes(seed):
    """From the true transform the optimiser can end a hair above the start's metric (the scan's
    noise puts the optimum a little off the truth; before, 7 of 36 such registrations of these
    scenes failed 'the metric rose', among them a root of seeds 1 and 2 and the child of seed 5):
    a rise within the metric's noise is no failure, and the bone stays within a fraction of a
    voxel of the truth."""
    base, pose, labels, truth, _ = _scene(20.0, seed=seed, noise=0.05)
    lab = sitk.GetArrayFromImage(labels)
    for label, name in ((1, "root"), (2, "child")):
        mask = dilate_mask(lab == label, base.GetSpacing(), 1.5)
        centre = voxel_points(base, lab == label).mean(axis=0)
        res = register_bone(base, pose, mask, initial=truth[name], center=centre, threads=1)
        assert res.ok, (name, res.reason)
        assert res.metric <= 1.01 * res.initial_metric, name
        mean, worst = _errors(base, labels, label, res.matrix, truth[name])
        assert mean <= 0.2 and worst <= 0.4, (name, mean, worst)


def test_a_registration_that_only_ends_worse_keeps_its_start():
    """A heavily smoothed level alone pulls the optimiser off a start at the true transform, to a
    metric far above it (a quarter, on this scene): the start is kept, and passes."""
    from volpipe.register import _Context, _register

    base, pose, labels, truth, _ = _scene(20.0, seed=0, noise=0.05)
    lab = sitk.GetArrayFromImage(labels)
    mask = dilate_mask(lab == 1, base.GetSpacing(), 1.5)
    ctx = _Context.make(sitk.Cast(base, sitk.sitkFloat32), sitk.Cast(pose, sitk.sitkFloat32))
    options = dict(center=voxel_points(base, lab == 1).mean(axis=0), levels=(8,), sampling=0.5, seed=1,
                   optimizer="lbfgs2", iterations=200, threads=1, min_ncc=0.5, max_self_ratio=4.0, polish=False)
    res = _register(ctx, mask, [truth["root"]], initial=truth["root"], **options)
    assert res.ok, res.reason
    np.testing.assert_array_equal(res.matrix, truth["root"])
    assert res.metric == res.initial_metric
    moved = _register(ctx, mask, [truth["root"]], initial=np.eye(4), **options)  # the start is not the initial
    assert moved.metric > 1.1 * res.metric  # where it went: a quarter worse than the start


def test_quality_check_rejects_a_registration_to_an_unrelated_scan():
    base, _, labels, _, _ = _scene(0.0, noise=0.03)
    other = sitk.GetImageFromArray(np.random.default_rng(5).normal(
        0.4, 0.2, sitk.GetArrayViewFromImage(base).shape).astype(np.float32))
    other.CopyInformation(base)
    lab = sitk.GetArrayFromImage(labels)
    mask = dilate_mask(lab == 2, base.GetSpacing(), 1.5)
    res = register_bone(base, other, mask, initial=np.eye(4),
                        center=voxel_points(base, lab == 2).mean(axis=0), levels=(2, 1))
    assert not res.ok
    assert res.reason



def test_a_start_that_carries_the_region_out_of_the_pose_scan_fails_quietly(capfd):
    """A start that maps the bone's region wholly outside the pose scan (as the rotation search's
    starts and LBFGS2's line search can): the result fails its check, and ITK prints nothing (it
    warned once per metric evaluation on standard error, some hundred and fifty times for one
    start of a phantom's finger bone)."""
    base, pose, labels, truth, _ = _scene(20.0, seed=0, noise=0.05)
    lab = sitk.GetArrayFromImage(labels)
    mask = dilate_mask(lab == 2, base.GetSpacing(), 1.5)
    away = rigid_matrix(np.eye(3), np.array([500.0, 0.0, 0.0])) @ truth["child"]
    shown = sitk.ProcessObject.GetGlobalWarningDisplay()
    res = register_bone(base, pose, mask, initial=away, center=voxel_points(base, lab == 2).mean(axis=0),
                        levels=(2, 1), threads=1)
    assert not res.ok
    assert "inside the pose scan" in res.reason
    assert "WARNING" not in capfd.readouterr().err
    assert sitk.ProcessObject.GetGlobalWarningDisplay() == shown  # the switch is restored

# ----------------------------------------------------------------------------- inputs, helpers
def test_bad_inputs_name_the_problem():
    base, pose, labels, _, _ = _scene(0.0)
    shifted = sitk.Image(labels)
    shifted.SetOrigin(tuple(np.array(labels.GetOrigin()) + 5.0))
    with pytest.raises(InputError, match="label map"):
        register_pose(base, pose, shifted, SKELETON)
    no_child = sitk.BinaryThreshold(labels, 1, 1, 1, 0)
    with pytest.raises(InputError, match="child"):
        register_pose(base, pose, no_child, SKELETON)
    mask = np.zeros(sitk.GetArrayViewFromImage(base).shape, bool)
    with pytest.raises(InputError, match="empty"):
        register_bone(base, pose, mask, initial=np.eye(4), center=np.zeros(3))
    with pytest.raises(InputError, match="optimizer"):
        register_bone(base, pose, sitk.GetArrayFromImage(labels) == 1, initial=np.eye(4),
                      center=np.zeros(3), optimizer="lbfgsb")


def test_dilate_mask_uses_physical_distance():
    mask = np.zeros((15, 21, 25), bool)
    mask[7, 10, 12] = True
    spacing_xyz = (0.5, 1.0, 2.0)
    out = dilate_mask(mask, spacing_xyz, 3.0)
    zyx = np.argwhere(out) - np.array([7, 10, 12])
    dist = np.linalg.norm(zyx * np.array(spacing_xyz)[::-1], axis=1)
    assert dist.max() <= 3.0 + 1e-9
    # every voxel within the radius is in
    grid = np.argwhere(np.ones_like(mask)) - np.array([7, 10, 12])
    inside = np.linalg.norm(grid * np.array(spacing_xyz)[::-1], axis=1) <= 3.0
    assert inside.sum() == out.sum()
    assert not mask[0, 0, 0] and mask.sum() == 1  # input untouched


def test_register_pose_is_accurate_on_coarse_anisotropic_voxels():
    # 0.98 x 0.98 x 1.25 mm voxels, fingers flexed up to 55 degrees: the polish's smoothing must
    # be isotropic in mm (a Gaussian of so many voxels per axis is anisotropic, and no longer
    # matches between the scans once the bone has turned), and the region's shell of soft tissue
    # wide enough to fix the twist of shafts that are nearly symmetric about their axis
    phantom_module = pytest.importorskip("volpipe.phantom")
    ph = phantom_module.make_phantom("small", seed=5, n_poses=5, voxel_scale=1.25)
    base, labels = ph.images[ph.base_pose], ph.labels[ph.base_pose]
    results = register_pose(base, ph.images["pose2"], labels, ph.skeleton, threads=1)
    errors = {}
    for bone, res in results.items():
        mean, worst = _errors(base, labels, ph.skeleton.bone(bone).label, res.matrix, ph.transforms["pose2"][bone])
        errors[bone] = (round(mean, 3), round(worst, 3))
        assert res.ok, (bone, res.reason)
    assert all(m <= 0.3 and x <= 0.6 for m, x in errors.values()), errors
