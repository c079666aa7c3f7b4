"""Tests of volpipe.animation: reading keyframe YAML and interpolating joint rotations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from volpipe.animation import Animation, read_animation, sample_rotations
from volpipe.io import InputError
from volpipe.joints import joint_angles
from volpipe.kinematics import joint_rotation, pose_bones
from volpipe.render import Camera

CONFIG = Path(__file__).resolve().parents[1] / "config" / "animations"


def _frame(theta_deg: float) -> dict[str, list[float]]:
    """An orthonormal right-handed joint frame (f x a = t), tilted so that it is not the identity."""
    r = Rotation.from_euler("zyx", [theta_deg, 10.0, -20.0], degrees=True).as_matrix()
    f, a = r[:, 0], r[:, 1]
    return {"flexion": f.tolist(), "abduction": a.tolist(), "twist": np.cross(f, a).tolist()}


def _joint(name, parent, child, centre, *, kind="ball", flex=(-30.0, 90.0), abd=(-30.0, 30.0)):
    hinge = kind == "hinge"
    return {
        "name": name, "parent": parent, "child": child, "center": list(centre), "kind": kind,
        "frame": _frame(len(name) * 7.0),
        "limits_deg": {"flexion": list(flex), "abduction": [-5.0, 5.0] if hinge else list(abd),
                       "twist": [-5.0, 5.0] if hinge else [-30.0, 30.0]},
    }


def _skeleton(fingers=("index",), limits=None) -> dict:
    """A palm with two-joint fingers: <f>_mcp (ball) and <f>_pip (hinge)."""
    limits = limits or {}
    bones = [{"name": "palm", "label": 1, "parent": None}]
    joints = []
    for k, f in enumerate(fingers):
        x = 20.0 * k
        bones += [{"name": f"{f}_proximal", "label": 2 + 3 * k, "parent": "palm"},
                  {"name": f"{f}_middle", "label": 3 + 3 * k, "parent": f"{f}_proximal"},
                  {"name": f"{f}_distal", "label": 4 + 3 * k, "parent": f"{f}_middle"}]
        joints += [
            _joint(f"{f}_mcp", "palm", f"{f}_proximal", (x, 0, 0), **limits.get("mcp", {})),
            _joint(f"{f}_pip", f"{f}_proximal", f"{f}_middle", (x, 20, 0), kind="hinge",
                   **limits.get("pip", {})),
            _joint(f"{f}_dip", f"{f}_middle", f"{f}_distal", (x, 32, 0), kind="hinge",
                   **limits.get("dip", {})),
        ]
    return {"space": "LPS-mm", "root": "palm", "bones": bones, "joints": joints}


def _write(tmp_path: Path, data: dict, name: str = "anim.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _basic(**over) -> dict:
    data = {
        "name": "wave",
        "frames": 5,
        "keyframes": [
            {"t": 0.0, "angles": {}},
            {"t": 0.5, "angles": {"index_mcp": {"flexion": 40, "abduction": 10},
                                  "index_pip": {"flexion": 60}}},
            {"t": 1.0, "angles": {"index_mcp": {"flexion": 20}}},
        ],
    }
    data.update(over)
    return data


def test_read_animation_fields(tmp_path):
    skel = _skeleton()
    anim = read_animation(_write(tmp_path, _basic(camera={"azimuth": 30, "view_up": [1, 0, 0]},
                                                  transfer="mri-bone")), skel)
    assert isinstance(anim, Animation)
    assert anim.n_frames == 5 and anim.times == (0.0, 0.5, 1.0)
    assert anim.joints == ["index_mcp", "index_pip"]
    assert anim.camera == Camera(azimuth=30.0, view_up=(1.0, 0.0, 0.0))
    assert anim.transfer == "mri-bone" and anim.clip_plane is None


def test_seconds_and_fps_give_frame_count_and_normalised_times(tmp_path):
    data = _basic(fps=10, duration=2.0)
    del data["frames"]
    data["keyframes"] = [{"time": 0.0, "angles": {}}, {"time": 1.0, "angles": {}},
                         {"time": 2.0, "angles": {"index_pip": {"flexion": 30}}}]
    anim = read_animation(_write(tmp_path, data), _skeleton())
    assert anim.n_frames == 21 and anim.fps == 10.0
    assert anim.times == (0.0, 0.5, 1.0)


def test_frames_at_keyframes_reproduce_keyframe_rotations(tmp_path):
    skel = _skeleton()
    anim = read_animation(_write(tmp_path, _basic()), skel)
    rots = sample_rotations(anim, skel)
    assert len(rots) == 5
    records = {j["name"]: j for j in skel["joints"]}
    for frame, key in ((0, 0), (2, 1), (4, 2)):
        for joint in anim.joints:
            expected = joint_rotation(records[joint], anim.keyframes[key].get(joint, {}))
            np.testing.assert_allclose(rots[frame][joint], expected, atol=1e-9)


@pytest.mark.parametrize("interpolation", ["spline", "slerp"])
def test_single_axis_motion_stays_a_rotation_about_that_axis(tmp_path, interpolation):
    skel = _skeleton()
    data = _basic(frames=21, interpolation=interpolation,
                  keyframes=[{"t": 0, "angles": {"index_pip": {"flexion": 0}}},
                             {"t": 1, "angles": {"index_pip": {"flexion": 80}}}])
    anim = read_animation(_write(tmp_path, data), skel)
    record = skel["joints"][1]
    axis = np.asarray(record["frame"]["flexion"])
    angles = []
    for frame in sample_rotations(anim, skel):
        r = frame["index_pip"]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)  # a rotation, not a lerp
        assert np.linalg.det(r) == pytest.approx(1.0)
        rv = Rotation.from_matrix(r).as_rotvec()
        if np.linalg.norm(rv) > 1e-9:
            np.testing.assert_allclose(rv / np.linalg.norm(rv), axis, atol=1e-7)
        angles.append(joint_angles(record, r)["flexion"])
    assert angles[0] == pytest.approx(0.0, abs=1e-9) and angles[-1] == pytest.approx(80.0)
    assert np.all(np.diff(angles) > 0)  # monotone: no overshoot between two keyframes


def _kink(anim: Animation, skel: dict) -> float:
    """Change of angular velocity (deg per frame) across the middle keyframe."""
    rots = sample_rotations(anim, skel)
    mid = anim.n_frames // 2
    r = [Rotation.from_matrix(rots[k]["index_mcp"]) for k in (mid - 1, mid, mid + 1)]
    before = (r[1] * r[0].inv()).as_rotvec(degrees=True)
    after = (r[2] * r[1].inv()).as_rotvec(degrees=True)
    return float(np.linalg.norm(after - before))


def test_spline_is_smooth_through_keyframes_where_slerp_kinks(tmp_path):
    skel = _skeleton()
    keys = [{"t": 0.0, "angles": {"index_mcp": {"flexion": 0}}},
            {"t": 0.5, "angles": {"index_mcp": {"flexion": 40, "abduction": 20}}},
            {"t": 1.0, "angles": {"index_mcp": {"flexion": 30, "abduction": -10}}}]
    spline = read_animation(_write(tmp_path, _basic(frames=201, keyframes=keys)), skel)
    slerp = read_animation(_write(tmp_path, _basic(frames=201, keyframes=keys,
                                                   interpolation="slerp"), "b.yaml"), skel)
    assert _kink(slerp, skel) > 0.2
    assert _kink(spline, skel) < 0.1 * _kink(slerp, skel)


def test_spline_overshoot_falls_back_within_limits(tmp_path):
    skel = _skeleton(limits={"pip": {"flex": (0.0, 61.0)}})
    keys = [{"t": 0.0, "angles": {"index_pip": {"flexion": 0}}},
            {"t": 0.3, "angles": {"index_pip": {"flexion": 60}}},
            {"t": 1.0, "angles": {"index_pip": {"flexion": 60}}}]
    anim = read_animation(_write(tmp_path, _basic(frames=41, keyframes=keys)), skel)
    record = skel["joints"][1]
    flex = [joint_angles(record, f["index_pip"])["flexion"] for f in sample_rotations(anim, skel)]
    assert max(flex) <= 61.0 + 1e-6 and min(flex) >= -1e-6


def test_rotations_drive_forward_kinematics(tmp_path):
    skel = _skeleton()
    anim = read_animation(_write(tmp_path, _basic(frames=9)), skel)
    tips = []
    for frame in sample_rotations(anim, skel):
        bones = pose_bones(skel, frame)
        tips.append(bones["index_distal"][:3, :3] @ [0.0, 40.0, 0.0] + bones["index_distal"][:3, 3])
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() > 0.5  # it moves
    assert steps.max() < 4.0 * np.median(steps)  # without jumps


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"keyframes": [{"t": 0, "angles": {"thumb_mcp": {"flexion": 5}}},
                        {"t": 1, "angles": {}}]}, "unknown joint 'thumb_mcp'"),
        ({"keyframes": [{"t": 0, "angles": {"index_mcp": {"bend": 5}}},
                        {"t": 1, "angles": {}}]}, "unknown angle"),
        ({"keyframes": [{"t": 0.6, "angles": {}}, {"t": 0.2, "angles": {}}]}, "strictly increasing"),
        ({"keyframes": [{"t": 0, "angles": {}}]}, "at least 2 keyframes"),
        ({"keyframes": [{"t": 0, "angles": {"index_pip": {"flexion": 120}}},
                        {"t": 1, "angles": {}}]}, "outside the joint's limits"),
        ({"keyframes": [{"t": 0, "angles": {"index_pip": {"abduction": 20}}},
                        {"t": 1, "angles": {}}]}, "outside the joint's limits"),
        ({"frames": 1}, "'frames' must be an integer >= 2"),
        ({"camera": {"azimuth": 3, "zoomz": 2}}, "unknown key(s) ['zoomz']"),
        ({"transfer": "mri-glow"}, "unknown transfer function"),
        ({"clip_plane": {"point": [0, 0], "normal": [1, 0, 0]}}, "clip_plane point"),
        ({"speed": 3}, "unknown key(s) ['speed']"),
    ],
)
def test_bad_animation_files_name_the_file_and_problem(tmp_path, change, fragment):
    path = _write(tmp_path, _basic(**change))
    with pytest.raises(InputError) as info:
        read_animation(path, _skeleton())
    assert str(path) in str(info.value)
    assert fragment in str(info.value)


def test_unknown_joint_message_lists_known_joints(tmp_path):
    path = _write(tmp_path, _basic(keyframes=[{"t": 0, "angles": {"pinky_mcp": {}}},
                                              {"t": 1, "angles": {}}]))
    with pytest.raises(InputError, match="index_dip, index_mcp, index_pip"):
        read_animation(path, _skeleton())


def test_missing_and_invalid_yaml(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_animation(tmp_path / "nope.yaml", _skeleton())
    bad = tmp_path / "bad.yaml"
    bad.write_text("keyframes: [\n")
    with pytest.raises(InputError, match="not valid YAML"):
        read_animation(bad, _skeleton())


# Limits that volpipe.joints.fit_joints derives for the phantom in the narrowest case: the
# phantom's base pose has MCP/PIP/DIP flexions of 12/15/8 deg and each joint's poses reach at least
# 85 % of its absolute range (0-70, 0-80, 0-50 deg), widened by the default 30 deg margin; MCP
# abduction is observed within +-12 deg around 0 and widened likewise.
_PHANTOM_LIMITS = {
    "mcp": {"flex": (-42.0, 77.5), "abd": (-30.0, 30.0)},
    "pip": {"flex": (-45.0, 83.0)},
    "dip": {"flex": (-38.0, 64.5)},
}


@pytest.mark.parametrize("name", ["fist", "spread"])
def test_shipped_animations_read_against_phantom_joints(name):
    skel = _skeleton(("index", "middle", "ring"), limits=_PHANTOM_LIMITS)
    anim = read_animation(CONFIG / f"{name}.yaml", skel)
    rots = sample_rotations(anim, skel)
    assert len(rots) == anim.n_frames >= 12
    records = {j["name"]: j for j in skel["joints"]}
    peak = rots[anim.n_frames // 2]
    if name == "fist":
        for f in ("index", "middle", "ring"):
            flex = [joint_angles(records[f"{f}_{j}"], peak[f"{f}_{j}"])["flexion"]
                    for j in ("mcp", "pip", "dip")]
            assert 60 <= flex[0] <= 75 and 70 <= flex[1] <= 85 and 40 <= flex[2] <= 50
    else:
        abd = {f: joint_angles(records[f"{f}_mcp"], peak[f"{f}_mcp"])["abduction"]
               for f in ("index", "middle", "ring")}
        assert abd["index"] == pytest.approx(15, abs=1) and abd["ring"] == pytest.approx(-15, abs=1)
        assert abd["middle"] == pytest.approx(0, abs=1e-6)
    # first and last frames are the base pose
    for frame in (rots[0], rots[-1]):
        for r in frame.values():
            np.testing.assert_allclose(r, np.eye(3), atol=1e-9)


def test_clamp_mode_keeps_angles_inside_fitted_limits(tmp_path, caplog):
    skel = _skeleton()  # index_pip is a hinge: abduction within +-5 deg, flexion within [-30, 90]
    path = _write(tmp_path, _basic(keyframes=[
        {"t": 0, "angles": {}},
        {"t": 1, "angles": {"index_pip": {"flexion": 120, "abduction": -15}}}]))
    with pytest.raises(InputError, match="outside the joint's limits"):
        read_animation(path, skel)
    with caplog.at_level("WARNING"):
        anim = read_animation(path, skel, out_of_limits="clamp")
    assert anim.keyframes[1]["index_pip"] == {"flexion": 90.0, "abduction": -5.0}
    assert "clamped" in caplog.text and str(path) in caplog.text
    with pytest.raises(InputError, match="out_of_limits"):
        read_animation(path, skel, out_of_limits="ignore")
