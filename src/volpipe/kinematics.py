"""Joint control: joint angles to per-bone transforms (forward kinematics).

The skeleton record is the ``skeleton.json`` form written by :func:`volpipe.joints.fit_joints`::

    {"space": "LPS-mm", "base_pose": ..., "root": "palm",
     "bones": [{"name", "label", "parent"}, ...],
     "joints": [{"name", "parent", "child", "center": [x, y, z], "kind",
                 "frame": {"flexion": [..], "abduction": [..], "twist": [..]},
                 "limits_deg": {"flexion": [lo, hi], ...}}, ...]}

Angle convention: the rotation of the child bone relative to its parent, about the joint centre,
is ``R = R(f, flexion) @ R(a, abduction) @ R(t, twist)`` (:func:`volpipe.spatial.rotation_matrix`,
angles in degrees, zero = base pose).  Bone transforms map base-pose physical points (LPS mm) to
posed physical points: ``T_root = root`` and ``T_child = T_parent @ rigid(R_joint, centre)``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from volpipe.io import InputError
from volpipe.spatial import rigid_matrix, rotation_matrix

__all__ = [
    "ANGLES",
    "joint_rotation",
    "pose_bones",
    "pose_from_angles",
    "read_pose",
    "read_pose_root",
    "read_pose_transforms",
]

#: Angle names of a joint frame, in the order they compose: ``R = R_f @ R_a @ R_t``.
ANGLES: tuple[str, ...] = ("flexion", "abduction", "twist")

_LIMIT_TOLERANCE_DEG = 1e-6


def joint_rotation(joint: Mapping[str, Any], angles: Mapping[str, float]) -> np.ndarray:
    """Rotation of a joint's child relative to its parent for the given angles.

    Parameters
    ----------
    joint : mapping
        One entry of ``skeleton["joints"]``: needs ``"name"`` and ``"frame"`` (unit axes per angle,
        LPS), optionally ``"limits_deg"`` (``[lo, hi]`` per angle).  An axis that is ``None`` (a
        hinge has no abduction axis, say) only accepts a zero angle.
    angles : mapping of str to float
        Degrees, keys among ``flexion``, ``abduction``, ``twist``; a missing key means 0.

    Returns
    -------
    ndarray of shape (3, 3)
        ``R(f, flexion) @ R(a, abduction) @ R(t, twist)``.

    Raises
    ------
    InputError
        For an unknown angle name, a non-finite angle, an angle about an axis the joint does not
        have, or an angle outside the joint's limits; the message names the joint and the angle.
    """
    name = joint.get("name", "?")
    unknown = sorted(set(angles) - set(ANGLES))
    if unknown:
        msg = f"joint {name!r}: unknown angle(s) {unknown}; known: {list(ANGLES)}"
        raise InputError(msg)
    frame = joint.get("frame") or {}
    limits = joint.get("limits_deg") or {}
    rotation = np.eye(3)
    for key in ANGLES:
        value = angles.get(key, 0.0)
        try:
            deg = float(value)
        except (TypeError, ValueError):
            raise InputError(f"joint {name!r}: angle {key!r} must be a number, got {value!r}") from None
        if not np.isfinite(deg):
            raise InputError(f"joint {name!r}: angle {key!r} is not finite ({value!r})")
        lim = limits.get(key)
        if lim is not None:
            lo, hi = float(lim[0]), float(lim[1])
            if not lo - _LIMIT_TOLERANCE_DEG <= deg <= hi + _LIMIT_TOLERANCE_DEG:
                msg = (
                    f"joint {name!r}: {key} {deg:g} deg is outside the joint's limits "
                    f"[{lo:g}, {hi:g}] deg"
                )
                raise InputError(msg)
        if deg == 0.0:
            continue
        axis = frame.get(key)
        if axis is None:
            msg = f"joint {name!r} has no {key} axis (kind {joint.get('kind')!r}); {key} must be 0"
            raise InputError(msg)
        rotation = rotation @ rotation_matrix(np.asarray(axis, dtype=float), np.radians(deg))
    return rotation


def pose_bones(
    skeleton: Mapping[str, Any],
    rotations: Mapping[str, np.ndarray],
    *,
    root: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Forward kinematics: per-bone base -> pose transforms from joint rotations.

    Parameters
    ----------
    skeleton : mapping
        ``skeleton.json`` record (``bones``, ``joints``, optionally ``root``).
    rotations : mapping of str to ndarray of shape (3, 3)
        Rotation of each joint's child relative to its parent (base-pose frame); joints left out
        stay at the base pose.
    root : ndarray of shape (4, 4), optional
        Transform of the root bone (identity by default).

    Returns
    -------
    dict of str to ndarray of shape (4, 4)
        One rigid matrix per bone, in topological order: ``T_root = root``,
        ``T_child = T_parent @ rigid_matrix(R_joint, 0, center=c_joint)``.

    Raises
    ------
    InputError
        For an unknown joint name, a matrix that is not a 3x3 rotation, or a malformed skeleton.
    """
    order, joint_of_child = _tree(skeleton)
    joints = {j["name"]: j for j in joint_of_child.values()}
    unknown = sorted(set(rotations) - set(joints))
    if unknown:
        msg = f"unknown joint(s) {unknown}; skeleton joints: {sorted(joints)}"
        raise InputError(msg)
    base = np.eye(4) if root is None else _check_root(np.asarray(root, dtype=float), "root")
    out: dict[str, np.ndarray] = {}
    for bone in order:
        joint = joint_of_child.get(bone)
        if joint is None:
            out[bone] = base.copy()
            continue
        rot = rotations.get(joint["name"])
        rot = np.eye(3) if rot is None else _check_rotation(
            np.asarray(rot, dtype=float), f"joint {joint['name']!r}"
        )
        local = rigid_matrix(rot, np.zeros(3), center=_center(joint))
        out[bone] = out[joint["parent"]] @ local
    return out


def pose_from_angles(
    skeleton: Mapping[str, Any],
    angles: Mapping[str, Mapping[str, float]],
    *,
    root: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per-bone transforms from joint angles in degrees.

    Parameters
    ----------
    skeleton : mapping
        ``skeleton.json`` record.
    angles : mapping of str to mapping of str to float
        ``{joint: {flexion: deg, abduction: deg, twist: deg}}``; missing joints/angles are 0.
    root : ndarray of shape (4, 4), optional
        Transform of the root bone.

    Returns
    -------
    dict of str to ndarray of shape (4, 4)
        As :func:`pose_bones`.
    """
    _, joint_of_child = _tree(skeleton)
    joints = {j["name"]: j for j in joint_of_child.values()}
    unknown = sorted(set(angles) - set(joints))
    if unknown:
        raise InputError(f"unknown joint(s) {unknown}; skeleton joints: {sorted(joints)}")
    rotations = {name: joint_rotation(joints[name], a) for name, a in angles.items()}
    return pose_bones(skeleton, rotations, root=root)


def read_pose(path: str | os.PathLike[str], skeleton: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """Read joint angles from a pose YAML file and check them against the skeleton.

    The file reads::

        joints:
          index_mcp: {flexion: 40, abduction: -5}
          index_pip: {flexion: 60}
        root: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]   # optional

    Parameters
    ----------
    path : path-like
        Pose YAML file.
    skeleton : mapping
        ``skeleton.json`` record.

    Returns
    -------
    dict of str to dict of str to float
        Degrees per joint and angle, as in the file (validated: known joints and angle names,
        numbers, within limits).

    Raises
    ------
    InputError
        Naming the file and the problem.
    """
    p = Path(path)
    data = _load_pose_yaml(p)
    _, joint_of_child = _tree(skeleton)
    joints = {j["name"]: j for j in joint_of_child.values()}
    raw = data.get("joints") or {}
    if not isinstance(raw, dict):
        raise InputError(f"pose file {p}: 'joints' must be a mapping of joint name to angles")
    out: dict[str, dict[str, float]] = {}
    for name, entry in raw.items():
        if name not in joints:
            raise InputError(f"pose file {p}: unknown joint {name!r}; skeleton joints: {sorted(joints)}")
        if entry is None:
            entry = {}
        if not isinstance(entry, dict):
            raise InputError(f"pose file {p}: joint {name!r} must map angle names to degrees")
        try:
            joint_rotation(joints[name], entry)
        except InputError as exc:
            raise InputError(f"pose file {p}: {exc}") from None
        out[str(name)] = {str(k): float(v) for k, v in entry.items()}
    return out


def read_pose_root(path: str | os.PathLike[str]) -> np.ndarray | None:
    """The optional ``root`` 4x4 rigid matrix of a pose YAML file (``None`` when absent)."""
    p = Path(path)
    data = _load_pose_yaml(p)
    if data.get("root") is None:
        return None
    try:
        root = np.asarray(data["root"], dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"pose file {p}: 'root' must be a 4x4 matrix of numbers") from None
    return _check_root(root, f"pose file {p}: 'root'")


def read_pose_transforms(path: str | os.PathLike[str], skeleton: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per-bone transforms of a pose YAML file: :func:`read_pose` + root + :func:`pose_from_angles`."""
    return pose_from_angles(skeleton, read_pose(path, skeleton), root=read_pose_root(path))


# ----------------------------------------------------------------------------- helpers
def _load_pose_yaml(p: Path) -> dict[str, Any]:
    if not p.exists():
        raise InputError(f"pose file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"pose file {p} is not valid YAML: {exc}") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"pose file {p} must hold a mapping with a 'joints' key")
    unknown = sorted(set(data) - {"joints", "root", "name", "description"})
    if unknown:
        raise InputError(f"pose file {p}: unknown top-level key(s) {unknown}")
    return data


def _tree(skeleton: Mapping[str, Any]) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """Bones in topological order and the joint record of each non-root bone."""
    bones = skeleton.get("bones")
    if not isinstance(bones, list) or not bones:
        raise InputError("skeleton record has no 'bones' list")
    parent = {}
    for b in bones:
        if "name" not in b:
            raise InputError("skeleton record: every bone needs a 'name'")
        parent[b["name"]] = b.get("parent")
    joint_of_child: dict[str, dict[str, Any]] = {}
    for j in skeleton.get("joints") or []:
        for key in ("name", "parent", "child", "center"):
            if key not in j:
                raise InputError(f"skeleton record: joint {j.get('name', '?')!r} has no {key!r}")
        if j["child"] not in parent or j["parent"] not in parent:
            raise InputError(f"skeleton record: joint {j['name']!r} links unknown bones")
        if parent[j["child"]] != j["parent"]:
            msg = (
                f"skeleton record: joint {j['name']!r} says {j['child']!r} hangs from "
                f"{j['parent']!r} but the bone list says {parent[j['child']]!r}"
            )
            raise InputError(msg)
        joint_of_child[j["child"]] = j
    roots = [b for b, p in parent.items() if p is None]
    if len(roots) != 1:
        raise InputError(f"skeleton record needs exactly one root bone, found {roots}")
    order: list[str] = []
    stack = [roots[0]]
    while stack:
        b = stack.pop(0)
        order.append(b)
        stack = [c for c, p in parent.items() if p == b] + stack
    if len(order) != len(parent):
        raise InputError("skeleton record: the bones do not form one tree")
    missing = [b for b in order[1:] if b not in joint_of_child]
    if missing:
        raise InputError(f"skeleton record: bone(s) {missing} have no joint to their parent")
    return order, joint_of_child


def _center(joint: Mapping[str, Any]) -> np.ndarray:
    c = np.asarray(joint["center"], dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"skeleton record: joint {joint['name']!r} centre must be 3 finite numbers")
    return c


def _check_rotation(rot: np.ndarray, what: str) -> np.ndarray:
    if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
        raise InputError(f"{what}: rotation must be a finite 3x3 matrix, got shape {rot.shape}")
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise InputError(f"{what}: matrix is not a proper rotation")
    return rot


def _check_root(root: np.ndarray, what: str) -> np.ndarray:
    if root.shape != (4, 4) or not np.all(np.isfinite(root)):
        raise InputError(f"{what} must be a finite 4x4 matrix, got shape {root.shape}")
    if not np.allclose(root[3], [0, 0, 0, 1]):
        raise InputError(f"{what}: last row must be [0, 0, 0, 1]")
    _check_rotation(root[:3, :3], what)
    return root
