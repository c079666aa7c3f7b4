"""Forward kinematics: joint angles -> bone transforms, pose files."""

from __future__ import annotations

import numpy as np
import pytest

from volpipe.io import InputError
from volpipe.kinematics import (
    joint_rotation,
    pose_bones,
    pose_from_angles,
    read_pose,
    read_pose_root,
    read_pose_transforms,
)
from volpipe.spatial import apply_matrix, rigid_matrix, rotation_angle_deg, rotation_matrix

RNG = np.random.default_rng(7)


def _frame(seed: int) -> dict[str, list[float]]:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return {"flexion": q[:, 0].tolist(), "abduction": q[:, 1].tolist(), "twist": q[:, 2].tolist()}


def _skeleton() -> dict:
    """palm -> prox -> dist, plus palm -> thumb; oblique joint frames."""
    bones = [
        {"name": "palm", "label": 1, "parent": None},
        {"name": "prox", "label": 2, "parent": "palm"},
        {"name": "dist", "label": 3, "parent": "prox"},
        {"name": "thumb", "label": 4, "parent": "palm"},
    ]
    lim = {"flexion": [-10, 90], "abduction": [-20, 20], "twist": [-15, 15]}
    joints = [
        {"name": "mcp", "parent": "palm", "child": "prox", "center": [10.0, 40.0, -3.0],
         "kind": "ball", "frame": _frame(1), "limits_deg": lim},
        {"name": "pip", "parent": "prox", "child": "dist", "center": [11.0, 62.0, -2.0],
         "kind": "hinge", "frame": {**_frame(2), "abduction": None, "twist": None},
         "limits_deg": {"flexion": [0, 110]}},
        {"name": "cmc", "parent": "palm", "child": "thumb", "center": [-15.0, 20.0, 1.0],
         "kind": "ball", "frame": _frame(3), "limits_deg": lim},
    ]
    return {"space": "LPS-mm", "root": "palm", "bones": bones, "joints": joints}


def test_joint_rotation_composes_flexion_abduction_twist():
    sk = _skeleton()
    j = sk["joints"][0]
    f, a, t = 30.0, -12.0, 7.0
    r = joint_rotation(j, {"flexion": f, "abduction": a, "twist": t})
    fr = {k: np.asarray(v) for k, v in j["frame"].items()}
    expected = (rotation_matrix(fr["flexion"], np.radians(f)) @ rotation_matrix(fr["abduction"], np.radians(a))
                @ rotation_matrix(fr["twist"], np.radians(t)))
    np.testing.assert_allclose(r, expected, atol=1e-12)
    # one angle alone: a rotation by exactly that angle about that axis
    r1 = joint_rotation(j, {"flexion": 42.0})
    assert rotation_angle_deg(r1) == pytest.approx(42.0, abs=1e-9)
    np.testing.assert_allclose(r1 @ fr["flexion"], fr["flexion"], atol=1e-12)
    np.testing.assert_allclose(joint_rotation(j, {}), np.eye(3), atol=1e-15)


def test_joint_rotation_errors_name_joint_angle_and_limits():
    j = _skeleton()["joints"][0]
    with pytest.raises(InputError, match=r"mcp.*flexion 95.*\[-10, 90\]"):
        joint_rotation(j, {"flexion": 95})
    with pytest.raises(InputError, match=r"mcp.*unknown angle.*roll"):
        joint_rotation(j, {"roll": 3})
    with pytest.raises(InputError, match="pip.*abduction"):
        joint_rotation(_skeleton()["joints"][1], {"abduction": 5})
    with pytest.raises(InputError, match="not finite"):
        joint_rotation(j, {"twist": float("nan")})


def test_pose_bones_round_trip_against_known_rotations():
    sk = _skeleton()
    rots = {name: rotation_matrix(RNG.normal(size=3), RNG.uniform(0.1, 1.0)) for name in ("mcp", "pip", "cmc")}
    root = rigid_matrix(rotation_matrix([0, 0, 1], 0.4), np.array([5.0, -2.0, 1.0]))
    t = pose_bones(sk, rots, root=root)
    assert list(t) == ["palm", "prox", "dist", "thumb"]
    np.testing.assert_allclose(t["palm"], root)
    centers = {j["name"]: np.asarray(j["center"]) for j in sk["joints"]}
    for j in sk["joints"]:
        parent, child = t[j["parent"]], t[j["child"]]
        # relative rotation child w.r.t. parent is the joint's rotation
        rel = np.linalg.inv(parent) @ child
        np.testing.assert_allclose(rel[:3, :3], rots[j["name"]], atol=1e-12)
        # the joint centre is where parent and child meet: both carry it to the same place
        c = centers[j["name"]]
        np.testing.assert_allclose(apply_matrix(child, c), apply_matrix(parent, c), atol=1e-10)
    # chained: dist = root @ rigid(R_mcp, c_mcp) @ rigid(R_pip, c_pip)
    expected = (root @ rigid_matrix(rots["mcp"], np.zeros(3), center=centers["mcp"])
                @ rigid_matrix(rots["pip"], np.zeros(3), center=centers["pip"]))
    np.testing.assert_allclose(t["dist"], expected, atol=1e-10)


def test_pose_from_angles_zero_is_base_pose_and_unknown_joint_fails():
    sk = _skeleton()
    t = pose_from_angles(sk, {"mcp": {}, "pip": {"flexion": 0.0}})
    for m in t.values():
        np.testing.assert_allclose(m, np.eye(4), atol=1e-15)
    t = pose_from_angles(sk, {"pip": {"flexion": 60.0}})
    assert rotation_angle_deg(t["dist"]) == pytest.approx(60.0)
    np.testing.assert_allclose(t["prox"], np.eye(4))
    with pytest.raises(InputError, match="unknown joint.*wrist"):
        pose_from_angles(sk, {"wrist": {"flexion": 1.0}})
    with pytest.raises(InputError, match="unknown joint.*wrist"):
        pose_bones(sk, {"wrist": np.eye(3)})
    with pytest.raises(InputError, match="not a proper rotation"):
        pose_bones(sk, {"mcp": np.diag([1.0, 1.0, -1.0])})


def test_read_pose_file(tmp_path):
    sk = _skeleton()
    p = tmp_path / "pose.yaml"
    p.write_text("joints:\n  mcp: {flexion: 30, abduction: -5}\n  pip: {flexion: 45}\n"
                 "root: [[1, 0, 0, 2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    angles = read_pose(p, sk)
    assert angles == {"mcp": {"flexion": 30.0, "abduction": -5.0}, "pip": {"flexion": 45.0}}
    root = read_pose_root(p)
    np.testing.assert_allclose(root[:3, 3], [2, 0, 0])
    t = read_pose_transforms(p, sk)
    for name, m in pose_from_angles(sk, angles, root=root).items():
        np.testing.assert_allclose(t[name], m)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("joints:\n  wrist: {flexion: 3}\n", "unknown joint 'wrist'"),
        ("joints:\n  mcp: {flexion: 300}\n", r"flexion 300.*limits"),
        ("joints:\n  mcp: {flexion: abc}\n", "must be a number"),
        ("joints: [1, 2]\n", "must be a mapping"),
        ("joints: {mcp: {flexion: 1}\n", "not valid YAML"),
        ("pose: {}\n", "unknown top-level"),
    ],
)
def test_read_pose_errors_name_the_file(tmp_path, text, pattern):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=pattern) as err:
        read_pose(p, _skeleton())
    assert str(p) in str(err.value)


def test_read_pose_root_errors(tmp_path):
    p = tmp_path / "pose.yaml"
    p.write_text("joints: {}\nroot: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    with pytest.raises(InputError, match="root"):
        read_pose_root(p)
    with pytest.raises(InputError, match="not found"):
        read_pose(tmp_path / "missing.yaml", _skeleton())
