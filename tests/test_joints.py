"""Tests of volpipe.joints: eq. 2 centre fit, rank decision, joint frames and angles."""

from __future__ import annotations

import numpy as np
import pytest

from volpipe.io import InputError
from volpipe.joints import fit_centre, fit_joints, joint_angles, prior_centre
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import invert_rigid, rigid_matrix, rotation_matrix


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _about(centre, axis, deg):
    """4x4 rotation by ``deg`` about the line through ``centre`` along ``axis``."""
    return rigid_matrix(rotation_matrix(_unit(axis), np.deg2rad(deg)), np.zeros(3), center=centre)


def _jitter(m, rng, *, rot_deg, trans_mm):
    """``m`` followed by a small random rigid motion (registration noise)."""
    axis = rng.normal(size=3)
    noise = rigid_matrix(rotation_matrix(_unit(axis), np.deg2rad(rot_deg * rng.normal())),
                         trans_mm * rng.normal(size=3))
    return noise @ m


# ----------------------------------------------------------------------------- fit_centre
def test_ball_centre_is_exact_without_noise():
    rng = np.random.default_rng(1)
    centre = np.array([12.0, -7.5, 40.0])
    rels = [_about(centre, rng.normal(size=3), rng.uniform(15, 60)) for _ in range(4)]
    fit = fit_centre(rels, centre + np.array([5.0, -3.0, 2.0]))
    assert fit["rank"] == 3 and fit["axis"] is None
    np.testing.assert_allclose(fit["center"], centre, atol=1e-8)
    assert fit["residual_mm"] < 1e-8
    assert fit["condition"] >= 1.0


def test_hinge_gives_axis_and_point_closest_to_prior():
    centre = np.array([3.0, 4.0, -5.0])
    axis = _unit([0.2, -1.0, 0.4])
    rels = [_about(centre, axis, a) for a in (20.0, 45.0, 80.0)]
    prior = centre + np.array([4.0, 1.0, -2.0])
    fit = fit_centre(rels, prior)
    assert fit["rank"] == 2
    assert abs(abs(fit["axis"] @ axis) - 1.0) < 1e-9
    expected = centre + ((prior - centre) @ axis) * axis  # projection of the prior onto the axis
    np.testing.assert_allclose(fit["center"], expected, atol=1e-8)


def test_two_poses_make_a_hinge_even_for_a_general_rotation():
    centre = np.array([0.0, 10.0, 20.0])
    fit = fit_centre([_about(centre, [1.0, 2.0, 3.0], 40.0)], centre + 3.0)
    assert fit["rank"] == 2
    # the fitted point is on the true axis
    d = fit["center"] - centre
    a = _unit([1.0, 2.0, 3.0])
    assert np.linalg.norm(d - (d @ a) * a) < 1e-8


def test_noisy_hinge_stays_rank_two_with_small_centre_error():
    rng = np.random.default_rng(7)
    centre = np.array([-20.0, 5.0, 33.0])
    axis = _unit([1.0, 0.3, -0.2])
    rels = [_jitter(_about(centre, axis, a), rng, rot_deg=0.5, trans_mm=0.05)
            for a in (10.0, 25.0, 40.0, 55.0)]
    fit = fit_centre(rels, centre + np.array([2.0, 2.0, 2.0]))
    assert fit["rank"] == 2
    d = fit["center"] - centre
    assert np.linalg.norm(d - (d @ axis) * axis) < 0.5
    assert np.degrees(np.arccos(min(1.0, abs(fit["axis"] @ axis)))) < 3.0


def test_registration_noise_does_not_turn_a_small_hinge_into_a_ball():
    rng = np.random.default_rng(11)
    centre, axis = np.array([1.0, 2.0, 3.0]), _unit([0.0, 1.0, 0.2])
    rels = [_jitter(_about(centre, axis, a), rng, rot_deg=2.0, trans_mm=0.05)
            for a in (8.0, 12.0, 16.0)]
    fit = fit_centre(rels, centre)
    s = fit["singular_values"]
    assert s[2] / s[0] > 0.1  # the noise alone passes the relative threshold
    assert fit["rank"] == 2
    # an off-axis motion well above the noise is a ball
    ball = [_about(centre, rotation_matrix([1.0, 0, 0], np.deg2rad(b)) @ axis, a)
            for a, b in ((10.0, 0.0), (20.0, 25.0), (30.0, -30.0))]
    assert fit_centre(ball, centre)["rank"] == 3


def test_twist_noise_about_the_bone_axis_does_not_make_a_ball():
    rng = np.random.default_rng(4)
    centre, axis = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    bone = np.array([0.0, 1.0, 0.0])  # the child lies along +y from the centre at rest
    rels = []
    for a in (20.0, 40.0, 60.0):
        twist = _about(centre, bone, rng.normal(0.0, 6.0))  # poorly registered twist
        rels.append(_about(centre, axis, a) @ twist)
    assert fit_centre(rels, centre)["rank"] == 3
    fit = fit_centre(rels, centre + np.array([2.0, 1.0, 0.0]), bone_axis=bone)
    assert fit["rank"] == 2
    assert np.degrees(np.arccos(min(1.0, abs(fit["axis"] @ axis)))) < 1.0
    d = fit["center"] - centre  # near the axis point closest to the prior (the twists pull a little)
    assert np.linalg.norm(d - (d @ axis) * axis) < 0.3 and abs(d @ axis - 2.0) < 0.3


def test_a_turn_about_the_bone_axis_is_the_motion_not_its_noise():
    """A joint that turns its bone about the bone's own axis (forearm rotation), with a little
    swing noise: its motion is its twist, so it is fitted as a hinge along the bone, not left as
    "no motion observed" (the swings alone are below the motion threshold)."""
    rng = np.random.default_rng(7)
    centre, bone = np.array([3.0, -2.0, 5.0]), _unit([0.2, 1.0, 0.1])
    rels = [_jitter(_about(centre, bone, a), rng, rot_deg=0.5, trans_mm=0.02) for a in (20.0, 45.0, 70.0)]
    fit = fit_centre(rels, centre + 4.0 * bone + np.array([1.0, 0.0, 0.0]), bone_axis=bone)
    assert fit["rank"] == 2
    assert np.degrees(np.arccos(min(1.0, abs(fit["axis"] @ bone)))) < 2.0
    d = fit["center"] - centre
    assert np.linalg.norm(d - (d @ bone) * bone) < 0.2  # on the bone's axis
    assert fit["residual_mm"] < 0.1


def test_a_joint_that_barely_moved_keeps_its_twist_noise_out():
    """A joint whose swings are below the motion threshold, with a few degrees of twist noise about
    the bone (most of its rotation, but within what registration does to a long bone): still "no
    motion observed", the centre the prior, not a hinge along the bone fitted to the noise."""
    rng = np.random.default_rng(3)
    centre, bone = np.array([3.0, -2.0, 5.0]), _unit([0.2, 1.0, 0.1])
    prior = centre + np.array([0.5, 0.0, 0.3])
    rels = [_about(centre, [1.0, 0.0, 0.0], 0.4 * rng.normal()) @ _about(centre, bone, rng.normal(0.0, 5.0))
            for _ in range(4)]
    fit = fit_centre(rels, prior, bone_axis=bone)
    assert fit["rank"] == 0
    np.testing.assert_allclose(fit["center"], prior)


def test_no_motion_returns_the_prior():
    prior = np.array([1.0, 2.0, 3.0])
    fit = fit_centre([np.eye(4), _about(prior + 5, [0, 0, 1], 0.5)], prior)
    assert fit["rank"] == 0
    np.testing.assert_allclose(fit["center"], prior)


def test_force_hinge_on_a_ball_motion():
    centre = np.zeros(3)
    rels = [_about(centre, [1, 0, 0], 40), _about(centre, [0, 1, 0], 30)]
    assert fit_centre(rels, np.ones(3))["rank"] == 3
    assert fit_centre(rels, np.ones(3), force_hinge=True)["rank"] == 2


# ----------------------------------------------------------------------------- angles
def test_joint_angles_invert_the_documented_composition():
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    f, a, t = q.T  # right-handed: f x a = t
    record = {"frame": {"flexion": f, "abduction": a, "twist": t}}
    for _ in range(20):
        flex, abd, tw = rng.uniform(-150, 150), rng.uniform(-80, 80), rng.uniform(-150, 150)
        r = (rotation_matrix(f, np.deg2rad(flex)) @ rotation_matrix(a, np.deg2rad(abd))
             @ rotation_matrix(t, np.deg2rad(tw)))
        got = joint_angles(record, r)
        np.testing.assert_allclose([got["flexion"], got["abduction"], got["twist"]], [flex, abd, tw],
                                   atol=1e-7)


def test_joint_angles_need_a_frame():
    with pytest.raises(InputError, match="frame"):
        joint_angles({"name": "knee"}, np.eye(3))


# ----------------------------------------------------------------------------- fit_joints
def _chain():
    """palm -> prox (ball at j1) -> dist (hinge at j2), bones along +y; true motions per pose."""
    skel = Skeleton((Bone("palm", 1), Bone("prox", 2, "palm", "mcp"), Bone("dist", 3, "prox", "pip")))
    j1, j2 = np.array([0.0, 30.0, 5.0]), np.array([0.0, 55.0, 5.0])
    summaries = {
        "palm": {"centroid": [0.0, 10.0, 5.0], "ends": [[0.0, -12.0, 5.0], [0.0, 32.0, 5.0]]},
        "prox": {"centroid": [0.0, 42.5, 5.0], "ends": [[0.0, 33.0, 5.0], [0.0, 57.0, 5.0]]},
        "dist": {"centroid": [0.0, 63.0, 5.0], "ends": [[0.0, 58.0, 5.0], [0.0, 70.0, 5.0]]},
    }
    hinge_axis = np.array([1.0, 0.0, 0.0])
    angles = {"p1": (30.0, 10.0, 20.0), "p2": (60.0, -12.0, 45.0), "p3": (15.0, 5.0, 70.0)}
    transforms = {"base": {b: np.eye(4) for b in skel.names}}
    for pose, (flex, abd, pip) in angles.items():
        world = rigid_matrix(rotation_matrix(_unit([0.1, 0.2, 1.0]), 0.1), np.array([2.0, -1.0, 3.0]))
        r1 = rotation_matrix(hinge_axis, np.deg2rad(flex)) @ rotation_matrix([0, 0, 1], np.deg2rad(abd))
        prox = world @ rigid_matrix(r1, np.zeros(3), center=j1)
        dist = prox @ _about(j2, hinge_axis, pip)
        transforms[pose] = {"palm": world, "prox": prox, "dist": dist}
    return skel, transforms, summaries, (j1, j2, hinge_axis), angles


def test_fit_joints_recovers_centres_kinds_frames_and_angles():
    skel, transforms, summaries, (j1, j2, axis), angles = _chain()
    rec = fit_joints(skel, transforms, summaries, base_pose="base")
    assert rec["space"] == "LPS-mm" and rec["root"] == "palm" and rec["base_pose"] == "base"
    assert [b["name"] for b in rec["bones"]] == ["palm", "prox", "dist"]
    mcp, pip = rec["joints"]
    assert (mcp["kind"], mcp["rank"], pip["kind"], pip["rank"]) == ("ball", 3, "hinge", 2)
    np.testing.assert_allclose(mcp["center"], j1, atol=1e-6)
    d = np.asarray(pip["center"]) - j2
    assert np.linalg.norm(d - (d @ axis) * axis) < 1e-6
    assert abs(abs(np.dot(pip["axis"], axis)) - 1) < 1e-9
    for j in (mcp, pip):
        f, a, t = (np.asarray(j["frame"][k]) for k in ("flexion", "abduction", "twist"))
        np.testing.assert_allclose(np.array([f, a, t]) @ np.array([f, a, t]).T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(np.cross(f, a), t, atol=1e-9)
        child = np.asarray(summaries[j["child"]]["centroid"])
        assert t @ _unit(child - np.asarray(j["center"])) > 0.9  # twist along the child bone
        assert set(j["observed_deg"]) == {"base", "p1", "p2", "p3"}
        for k in ("flexion", "abduction", "twist"):
            lo, hi = j["limits_deg"][k]
            assert -180 <= lo <= hi <= 180
            assert all(lo <= o[k] <= hi for o in j["observed_deg"].values())
    # the hinge flexion equals the true pip angle (positive: sign chosen from the observations)
    for pose, (_, _, pip_deg) in angles.items():
        obs = pip["observed_deg"][pose]
        assert abs(obs["flexion"] - pip_deg) < 1e-6
        assert abs(obs["abduction"]) < 1e-6 and abs(obs["twist"]) < 1e-6
    assert pip["limits_deg"]["abduction"][1] - pip["limits_deg"]["abduction"][0] <= 10.0 + 1e-9
    # the angles reproduce the relative rotations through the documented composition
    for pose in angles:
        for j in (mcp, pip):
            rel = invert_rigid(transforms[pose][j["parent"]]) @ transforms[pose][j["child"]]
            o = j["observed_deg"][pose]
            f, a, t = (np.asarray(j["frame"][k]) for k in ("flexion", "abduction", "twist"))
            r = (rotation_matrix(f, np.deg2rad(o["flexion"])) @ rotation_matrix(a, np.deg2rad(o["abduction"]))
                 @ rotation_matrix(t, np.deg2rad(o["twist"])))
            np.testing.assert_allclose(r, rel[:3, :3], atol=1e-9)


def test_fit_joints_with_two_poses_reports_hinges_and_uses_missing_bones_safely():
    skel, transforms, summaries, _, _ = _chain()
    two = {"base": transforms["base"], "p2": transforms["p2"]}
    rec = fit_joints(skel, two, summaries, base_pose="base")
    assert all(j["kind"] == "hinge" and j["rank"] == 2 and j["note"] for j in rec["joints"])
    partial = {"p1": dict(transforms["p1"]), "p2": transforms["p2"]}
    del partial["p1"]["dist"]  # a failed registration left out
    rec = fit_joints(skel, partial, summaries, base_pose="base")
    pip = rec["joints"][1]
    assert pip["poses_used"] == ["p2"] and pip["rank"] == 2


def test_a_hinge_that_turns_its_bone_about_the_bone_axis_keeps_that_axis_as_flexion():
    """The distal bone turned about its own long axis (y, through the joint: forearm rotation):
    fitted as a hinge whose axis and flexion axis are the bone's, the turns read as flexion."""
    skel, transforms, summaries, (_, j2, _), _ = _chain()
    turns = {"p1": 25.0, "p2": 50.0, "p3": 80.0}
    for pose, deg in turns.items():
        transforms[pose]["dist"] = transforms[pose]["prox"] @ _about(j2, [0.0, 1.0, 0.0], deg)
    pip = fit_joints(skel, transforms, summaries, base_pose="base")["joints"][1]
    assert (pip["kind"], pip["rank"]) == ("hinge", 2)
    assert abs(abs(pip["axis"][1]) - 1.0) < 1e-6
    np.testing.assert_allclose(pip["frame"]["flexion"], pip["axis"], atol=1e-12)
    for pose, deg in turns.items():
        obs = pip["observed_deg"][pose]
        assert abs(obs["flexion"] - deg) < 1e-6 and abs(obs["abduction"]) < 1e-6 and abs(obs["twist"]) < 1e-6


def test_fit_joints_bad_input():
    skel, transforms, summaries, _, _ = _chain()
    with pytest.raises(InputError, match="kinds"):
        fit_joints(skel, transforms, summaries, base_pose="base", kinds={"mcp": "saddle"})
    bad = {k: v for k, v in summaries.items() if k != "prox"}
    with pytest.raises(InputError, match="prox"):
        fit_joints(skel, transforms, bad, base_pose="base")


def test_prior_centre_is_the_child_end_next_to_the_parent():
    _, _, summaries, _, _ = _chain()
    np.testing.assert_allclose(prior_centre(summaries, "palm", "prox"), [0.0, 33.0, 5.0])
    np.testing.assert_allclose(prior_centre(summaries, "prox", "dist"), [0.0, 58.0, 5.0])
    # a wide parent with the child off its long axis: the child's end, not the parent's
    obb_only = {"palm": {"centroid": [0, 0, 0], "obb": {"center": [0, 0, 0], "axes": np.eye(3),
                                                          "extents": [40.0, 20.0, 8.0]}},
                "finger": {"centroid": [14.0, 20.0, 0.0],
                           "obb": {"center": [14.0, 20.0, 0.0], "axes": np.eye(3)[[1, 0, 2]],
                                   "extents": [16.0, 5.0, 5.0]}}}
    np.testing.assert_allclose(prior_centre(obb_only, "palm", "finger"), [14.0, 12.0, 0.0])


def test_explicit_priors_place_a_hinge_centre_on_its_axis():
    skel, transforms, summaries, (_, j2, axis), _ = _chain()
    two = {"base": transforms["base"], "p2": transforms["p2"]}
    target = j2 + np.array([3.0, 0.0, 0.0])  # on the pip axis (x), 3 mm off
    rec = fit_joints(skel, two, summaries, base_pose="base", priors={"pip": target})
    pip = rec["joints"][1]
    np.testing.assert_allclose(pip["prior"], target)
    np.testing.assert_allclose(pip["center"], target, atol=1e-6)
