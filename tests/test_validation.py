"""volpipe.validation: joint angles read off registered transforms reach them again; poses that
cannot be left out are named with the reason."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from scenes import oblique_grid, on_grid, two_bone_limb

from volpipe.bones import bone_summaries
from volpipe.deform import deform_volume
from volpipe.kinematics import joint_rotation, pose_bones
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import rigid_matrix, rotation_matrix
from volpipe.validation import leave_one_pose_out, reach_by_joint_angles


def _frame(seed: int) -> dict[str, list[float]]:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return {"flexion": q[:, 0].tolist(), "abduction": q[:, 1].tolist(), "twist": q[:, 2].tolist()}


def _fitted() -> dict:
    """palm -> prox (ball joint) -> dist (hinge: abduction and twist in a narrow band), oblique frames,
    as fit_joints writes them."""
    return {
        "space": "LPS-mm", "root": "palm",
        "bones": [{"name": "palm", "label": 1, "parent": None}, {"name": "prox", "label": 2, "parent": "palm"},
                  {"name": "dist", "label": 3, "parent": "prox"}],
        "joints": [
            {"name": "mcp", "parent": "palm", "child": "prox", "center": [10.0, 40.0, -3.0], "kind": "ball",
             "frame": _frame(1), "limits_deg": {"flexion": [-10, 90], "abduction": [-20, 20], "twist": [-15, 15]}},
            {"name": "pip", "parent": "prox", "child": "dist", "center": [11.0, 62.0, -2.0], "kind": "hinge",
             "frame": _frame(2), "limits_deg": {"flexion": [0, 110], "abduction": [-5, 5], "twist": [-5, 5]}},
        ],
    }


def _posed(angles: dict[str, dict[str, float]], root: np.ndarray) -> dict[str, np.ndarray]:
    fitted = _fitted()
    limitless = {j["name"]: joint_rotation({**j, "limits_deg": {}}, angles[j["name"]]) for j in fitted["joints"]}
    return pose_bones(fitted, limitless, root=root)


ROOT = rigid_matrix(rotation_matrix([0.3, -1.0, 0.5], 0.4), np.array([4.0, -7.0, 2.5]))


def test_angles_read_off_registered_transforms_reach_them_again():
    registered = _posed({"mcp": {"flexion": 35.0, "abduction": -8.0, "twist": 5.0}, "pip": {"flexion": 70.0}}, ROOT)
    for clip in (False, True):
        reached, beyond = reach_by_joint_angles(_fitted(), registered, root="palm", within_limits=clip)
        assert beyond == {}
        for bone, matrix in registered.items():
            np.testing.assert_allclose(reached[bone], matrix, atol=1e-9, err_msg=bone)


def test_angles_beyond_the_limits_are_clipped_and_named():
    """A hinge flexed 20 degrees past its limit: joint control reaches the limit, and says by how
    much it fell short; without clipping the registered pose is reached."""
    registered = _posed({"mcp": {"flexion": 10.0}, "pip": {"flexion": 130.0}}, ROOT)
    reached, beyond = reach_by_joint_angles(_fitted(), registered, root="palm", within_limits=True)
    assert set(beyond) == {"pip"} and beyond["pip"]["flexion"] == pytest.approx(20.0, abs=1e-6)
    at_limit = _posed({"mcp": {"flexion": 10.0}, "pip": {"flexion": 110.0}}, ROOT)
    for bone in registered:
        np.testing.assert_allclose(reached[bone], at_limit[bone], atol=1e-9, err_msg=bone)
    free, none = reach_by_joint_angles(_fitted(), registered, root="palm", within_limits=False)
    assert none == {}
    np.testing.assert_allclose(free["dist"], registered["dist"], atol=1e-9)


def test_a_bone_without_a_transform_is_named():
    registered = _posed({"mcp": {}, "pip": {}}, ROOT)
    del registered["dist"]
    with pytest.raises(ValueError, match="dist"):
        reach_by_joint_angles(_fitted(), registered, root="palm", within_limits=False)


def test_poses_that_cannot_be_left_out_are_skipped_with_the_reason():
    """A pose with a bone whose registration failed, and the only pose besides the base (no pose
    is left to fit the joints from): skipped before anything is computed, the reason named."""
    skeleton = Skeleton((Bone("palm", 1), Bone("prox", 2, "palm", "mcp"), Bone("dist", 3, "prox", "pip")))
    image = sitk.Image([4, 4, 4], sitk.sitkFloat32)
    eye = {"matrix": np.eye(4).tolist(), "ok": True}
    every = {b: eye for b in skeleton.names}
    failed = {**every, "dist": {**eye, "ok": False, "reason": "the metric rose"}}
    for records, reason in (({"pose0": every, "pose1": every}, "no other pose"),
                            ({"pose0": every, "pose1": failed, "pose2": failed}, "'dist'")):
        out = leave_one_pose_out(image, {}, image, skeleton, {}, records, None, base_pose="pose0", body=image)
        assert out["poses"] == {}
        assert set(out["skipped"]) == set(records) - {"pose0"}
        assert all(reason in r for r in out["skipped"].values()), out["skipped"]


def test_a_subject_without_true_labels_is_reached_by_joint_angles_and_clipped_at_the_limits():
    """A scanned subject (no true labels): two bones, the child flexed 15, 30 and 45 degrees about
    a hinge in three pose scans (made by the volume SSD with the weights as they are, so that the
    calibration on the other poses picks no sharpening).  Each pose left out is reached again by its joint angles (bone
    centroids within 0.05 mm of the registered, the same smoothed NCC); with limits of 5 degrees
    beyond what the other poses showed, the 45-degree pose is clipped by 10 degrees of flexion and
    reached worse, the 30-degree pose (inside the others' range) not at all; no bone Dice is
    claimed."""
    grid = oblique_grid()
    limb = two_bone_limb(grid, blend_mm=2.0)
    base, labels = on_grid(limb["rest"], grid), on_grid(limb["labels"], grid)
    skeleton = Skeleton((Bone("a", 1), Bone("b", 2, "a", "b")))
    flexion = {"rest": 0.0, "p15": 15.0, "p30": 30.0, "p45": 45.0}
    transforms = {p: {"a": np.eye(4), "b": rigid_matrix(rotation_matrix(limb["hinge"], np.radians(deg)),
                                                        np.zeros(3), center=limb["center"])}
                  for p, deg in flexion.items()}
    body = on_grid(limb["body"].astype(np.uint8), grid)
    scans = {p: deform_volume(base, limb["weights"], t, reference=grid, body=body).image
             for p, t in transforms.items()}
    registrations = {p: {b: {"matrix": m.tolist(), "ok": True} for b, m in t.items()} for p, t in transforms.items()}
    summaries = bone_summaries(labels, skeleton)

    out = leave_one_pose_out(base, scans, labels, skeleton, summaries, registrations, limb["weights"],
                             base_pose="rest", body=body,
                             joint_options={"margin_deg": 5.0})

    assert out["skipped"] == {} and set(out["poses"]) == {"p15", "p30", "p45"}
    for pose, record in out["poses"].items():
        assert record["joints_fitted_from"] == sorted(set(flexion) - {pose})
        assert record["sharpness"] == 1.0  # the other scans were made with the weights as they are
        figures = record["figures"]
        assert all("bone_dice_mean" not in f for f in figures.values()), figures
        assert record["centroid_error_mm"]["all_angles"]["max"] < 0.05, (pose, record["centroid_error_mm"])
        assert abs(figures["all_angles"]["ncc_smoothed"] - figures["registered"]["ncc_smoothed"]) < 1e-3
    clipped = out["poses"]["p45"]
    assert list(clipped["angles_beyond_limits_deg"]) == ["b"], clipped["angles_beyond_limits_deg"]
    assert abs(abs(clipped["angles_beyond_limits_deg"]["b"]["flexion"]) - 10.0) < 0.5
    assert clipped["centroid_error_mm"]["within_limits"]["max"] > 0.5
    assert clipped["figures"]["within_limits"]["ncc_smoothed"] < clipped["figures"]["all_angles"]["ncc_smoothed"] - 0.01
    inside = out["poses"]["p30"]
    assert inside["angles_beyond_limits_deg"] == {}
    assert inside["centroid_error_mm"]["within_limits"]["max"] < 0.05
