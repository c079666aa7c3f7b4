"""Joint-angle animations: keyframes read from YAML, interpolated as rotations.

An animation file reads::

    name: fist
    frames: 24                 # or: fps: 12, duration: 2.0 (seconds)
    interpolation: spline      # or slerp (piecewise geodesic); spline is C2-smooth
    keyframes:
      - t: 0.0                 # normalised time in [0, 1]; or time: seconds (with fps)
        angles: {}             # a joint left out of a keyframe is at the base pose (angles 0)
      - t: 1.0
        angles:
          index_mcp: {flexion: 70, abduction: 0, twist: 0}
    camera: {azimuth: 30, elevation: 20, projection: perspective}   # optional, Camera fields
    transfer: mri-skin         # optional, a transfer-function preset
    clip_plane: {point: [x, y, z], normal: [nx, ny, nz]}             # optional, LPS mm

Angles are degrees relative to the base pose, in the joint frames of ``skeleton.json``
(:func:`volpipe.kinematics.joint_rotation`: ``R = R(f, flexion) @ R(a, abduction) @ R(t, twist)``).
Each joint's keyframe rotations are interpolated with :class:`scipy.spatial.transform.RotationSpline`
(C2-smooth through the keyframes) or :class:`~scipy.spatial.transform.Slerp`; a spline that would
leave the joint's limits between keyframes (overshoot) falls back to Slerp for that joint, which
stays on the geodesic between neighbouring keyframes.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation, RotationSpline, Slerp

from volpipe.io import InputError
from volpipe.kinematics import ANGLES, joint_rotation
from volpipe.render import Camera, transfer_function

__all__ = ["Animation", "read_animation", "sample_rotations", "joint_records"]

log = logging.getLogger(__name__)

_TOP_KEYS = {"name", "frames", "fps", "duration", "keyframes", "camera", "transfer",
             "clip_plane", "interpolation", "description"}
_LIMIT_TOLERANCE_DEG = 0.5


@dataclass(frozen=True)
class Animation:
    """A validated joint-angle animation.

    Attributes
    ----------
    name : str
    times : tuple of float, shape (K,)
        Normalised keyframe times, strictly increasing, in [0, 1].
    keyframes : tuple of dict, length K
        Per keyframe: joint -> {angle name -> degrees} (joints left out are at angles 0).
    n_frames : int
        Frames to render, sampled evenly from the first to the last keyframe time.
    fps : float
        Frame rate of the movie.
    camera : Camera
    transfer : str or None
        Transfer-function preset, ``None``: the caller's default.
    clip_plane : ((x, y, z), (nx, ny, nz)) or None
        LPS mm.
    interpolation : {"spline", "slerp"}
    source : str
        Where the animation came from, for messages.
    """

    name: str
    times: tuple[float, ...]
    keyframes: tuple[dict[str, dict[str, float]], ...]
    n_frames: int
    fps: float = 12.0
    camera: Camera = Camera()
    transfer: str | None = None
    clip_plane: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    interpolation: str = "spline"
    source: str = "animation"

    @property
    def joints(self) -> list[str]:
        """Joints that any keyframe moves, in first-appearance order."""
        seen: dict[str, None] = {}
        for key in self.keyframes:
            seen.update(dict.fromkeys(key))
        return list(seen)

    @property
    def frame_times(self) -> np.ndarray:
        """Normalised time of each frame, shape (n_frames,)."""
        return np.linspace(self.times[0], self.times[-1], self.n_frames)


def joint_records(skeleton: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Joint records of a ``skeleton.json`` record by joint name."""
    joints = skeleton.get("joints")
    if not isinstance(joints, list):
        raise InputError("skeleton record has no 'joints' list (is it a skeleton.json?)")
    return {str(j["name"]): j for j in joints if isinstance(j, Mapping) and "name" in j}


# ----------------------------------------------------------------------------- reading
def read_animation(
    path: str | os.PathLike[str], skeleton: Mapping[str, Any], *, out_of_limits: str = "error"
) -> Animation:
    """Read and validate an animation YAML file against a skeleton.

    Parameters
    ----------
    path : path-like
        Animation YAML (see the module docstring).
    skeleton : mapping
        ``skeleton.json`` record (joint frames and limits from :func:`volpipe.joints.fit_joints`).
    out_of_limits : {"error", "clamp"}
        What an angle outside its joint's limits does: raise, or be clamped into the limits
        with a logged warning (an angle about an axis the joint lacks becomes 0).  Use "clamp"
        when one animation file serves subjects whose fitted limits differ.

    Returns
    -------
    Animation

    Raises
    ------
    InputError
        Naming the file, for: a missing or non-YAML file, unknown keys, an unknown joint (the
        message lists the skeleton's joints), an unknown angle name, an angle outside the joint's
        limits, fewer than 2 keyframes, times not strictly increasing or outside their range, a
        bad frame count, camera, transfer function or clipping plane.
    """
    p = Path(path)
    where = f"animation file {p}"
    if not p.exists():
        raise InputError(f"{where} not found")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"{where} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise InputError(f"{where} must hold a mapping with 'keyframes'")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {unknown}; known: {sorted(_TOP_KEYS)}")
    if out_of_limits not in ("error", "clamp"):
        raise InputError(f"read_animation: out_of_limits must be 'error' or 'clamp', not {out_of_limits!r}")
    joints = joint_records(skeleton)
    fps, n_frames, duration = _frame_count(data, where)
    times, keyframes = _keyframes(data.get("keyframes"), joints, duration, where,
                                  clamp=out_of_limits == "clamp")
    interpolation = str(data.get("interpolation", "spline"))
    if interpolation not in ("spline", "slerp"):
        raise InputError(f"{where}: interpolation must be 'spline' or 'slerp', not {interpolation!r}")
    transfer = data.get("transfer")
    if transfer is not None:
        try:
            transfer_function(str(transfer))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        transfer = str(transfer)
    return Animation(
        name=str(data.get("name") or p.name.split(".")[0]),
        times=times,
        keyframes=keyframes,
        n_frames=n_frames,
        fps=fps,
        camera=_camera(data.get("camera"), where),
        transfer=transfer,
        clip_plane=_clip_plane(data.get("clip_plane"), where),
        interpolation=interpolation,
        source=where,
    )


def _positive_number(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise InputError(f"{what} must be a positive number, not {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a positive number, not {value!r}") from None
    if not (np.isfinite(number) and number > 0):
        raise InputError(f"{what} must be a positive number, not {value!r}")
    return number


def _frame_count(data: Mapping[str, Any], where: str) -> tuple[float, int, float | None]:
    """(fps, number of frames, duration in seconds or None) from ``frames`` or fps + duration."""
    fps = _positive_number(data.get("fps", 12.0), f"{where}: 'fps'")
    duration = data.get("duration")
    if duration is not None:
        duration = _positive_number(duration, f"{where}: 'duration'")
    if "frames" in data:
        frames = data["frames"]
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 2:
            raise InputError(f"{where}: 'frames' must be an integer >= 2, not {frames!r}")
        return fps, frames, duration
    if duration is None:
        raise InputError(f"{where}: give 'frames', or 'fps' and 'duration' (seconds)")
    return fps, max(2, int(round(fps * duration)) + 1), duration


def _keyframes(
    raw: Any, joints: Mapping[str, Mapping[str, Any]], duration: float | None, where: str,
    *, clamp: bool = False,
) -> tuple[tuple[float, ...], tuple[dict[str, dict[str, float]], ...]]:
    if not isinstance(raw, list) or len(raw) < 2:
        n = len(raw) if isinstance(raw, list) else 0
        raise InputError(f"{where}: 'keyframes' must be a list of at least 2 keyframes, got {n}")
    times: list[float] = []
    keys: list[dict[str, dict[str, float]]] = []
    seconds = None
    for i, key in enumerate(raw):
        what = f"{where}: keyframe {i}"
        if not isinstance(key, dict):
            raise InputError(f"{what} must be a mapping with 't' (or 'time') and 'angles'")
        extra = sorted(set(key) - {"t", "time", "angles"})
        if extra:
            raise InputError(f"{what}: unknown key(s) {extra}; known: ['angles', 't', 'time']")
        if ("t" in key) == ("time" in key):
            raise InputError(f"{what} needs exactly one of 't' (0..1) or 'time' (seconds)")
        uses_seconds = "time" in key
        if seconds is None:
            seconds = uses_seconds
        elif seconds != uses_seconds:
            raise InputError(f"{what}: do not mix 't' and 'time' between keyframes")
        value = key["time" if uses_seconds else "t"]
        try:
            t = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{what}: time must be a number, not {value!r}") from None
        if not np.isfinite(t) or t < 0 or (not uses_seconds and t > 1):
            raise InputError(f"{what}: time {value!r} must lie in [0, 1] for 't', >= 0 for 'time'")
        times.append(t)
        keys.append(_angles(key.get("angles"), joints, what, clamp=clamp))
    if any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise InputError(f"{where}: keyframe times must be strictly increasing, got {times}")
    if seconds:
        total = duration if duration is not None else times[-1]
        if times[-1] > total + 1e-9:
            raise InputError(
                f"{where}: keyframe time {times[-1]:g} s is after the duration {total:g} s"
            )
        times = [t / total for t in times]
    return tuple(times), tuple(keys)


def _angles(
    raw: Any, joints: Mapping[str, Mapping[str, Any]], what: str, *, clamp: bool = False
) -> dict[str, dict[str, float]]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise InputError(f"{what}: 'angles' must map joint names to {{flexion, abduction, twist}}")
    out: dict[str, dict[str, float]] = {}
    for name, entry in raw.items():
        if name not in joints:
            raise InputError(
                f"{what}: unknown joint {name!r}; skeleton joints: {', '.join(sorted(joints))}"
            )
        entry = {} if entry is None else entry
        if not isinstance(entry, dict):
            raise InputError(f"{what}: joint {name!r} must map angle names {list(ANGLES)} to degrees")
        if clamp:
            entry = _clamped(joints[name], entry, f"{what}: joint {name!r}")
        try:
            joint_rotation(joints[name], entry)  # checks names, numbers, axes and limits
        except InputError as exc:
            raise InputError(f"{what}: {exc}") from None
        out[str(name)] = {str(k): float(v) for k, v in entry.items()}
    return out


def _clamped(record: Mapping[str, Any], entry: Mapping[str, Any], what: str) -> dict[str, Any]:
    """``entry`` with numeric angles clamped into the joint's limits (warnings logged)."""
    limits = record.get("limits_deg") or {}
    frame = record.get("frame") or {}
    out = dict(entry)
    for key, value in entry.items():
        if key not in ANGLES or isinstance(value, bool):
            continue
        try:
            deg = float(value)
        except (TypeError, ValueError):
            continue  # joint_rotation reports it
        lo, hi = (float(v) for v in limits.get(key) or (-np.inf, np.inf))
        if frame.get(key) is None and key in frame:
            lo = hi = 0.0
        if not lo <= deg <= hi:
            new = float(np.clip(deg, lo, hi))
            log.warning("%s: %s %g deg clamped to %g (limits [%g, %g])", what, key, deg, new, lo, hi)
            out[key] = new
    return out


def _camera(raw: Any, where: str) -> Camera:
    if raw is None:
        return Camera()
    if not isinstance(raw, dict):
        raise InputError(f"{where}: 'camera' must be a mapping of Camera fields")
    fields = {f.name for f in dataclasses.fields(Camera)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise InputError(f"{where}: camera: unknown key(s) {unknown}; known: {sorted(fields)}")
    opts = {}
    for key, value in raw.items():
        if key in ("focal_point", "view_up", "base_direction") and value is not None:
            vec = np.asarray(value, dtype=float) if isinstance(value, list) else None
            if vec is None or vec.shape != (3,) or not np.all(np.isfinite(vec)):
                raise InputError(f"{where}: camera {key} must be a list of 3 numbers, not {value!r}")
            value = tuple(float(v) for v in vec)
        elif key == "projection":
            value = str(value)
        elif value is not None:
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise InputError(f"{where}: camera {key} must be a number, not {value!r}") from None
        opts[key] = value
    try:
        return Camera(**opts)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def _clip_plane(raw: Any, where: str):
    if raw is None:
        return None
    if not isinstance(raw, dict) or set(raw) != {"point", "normal"}:
        raise InputError(f"{where}: 'clip_plane' must be {{point: [x, y, z], normal: [x, y, z]}}")
    out = []
    for key in ("point", "normal"):
        try:
            vec = np.asarray(raw[key], dtype=float)
        except (TypeError, ValueError):
            vec = np.zeros(0)
        if vec.shape != (3,) or not np.all(np.isfinite(vec)):
            raise InputError(f"{where}: clip_plane {key} must be 3 numbers, not {raw[key]!r}")
        out.append(tuple(float(v) for v in vec))
    if np.linalg.norm(out[1]) == 0:
        raise InputError(f"{where}: clip_plane normal must not be zero")
    return out[0], out[1]


# ----------------------------------------------------------------------------- sampling
def sample_rotations(
    animation: Animation, skeleton: Mapping[str, Any]
) -> list[dict[str, np.ndarray]]:
    """Per-frame joint rotations of an animation.

    Parameters
    ----------
    animation : Animation
        From :func:`read_animation`.
    skeleton : mapping
        The ``skeleton.json`` record it was read against.

    Returns
    -------
    list of dict of str to ndarray of shape (3, 3), length ``animation.n_frames``
        Per frame, the rotation of every joint the animation moves (child relative to parent,
        base-pose space; joints not in the animation stay at the base pose), for
        :func:`volpipe.kinematics.pose_bones`.  Frames at keyframe times reproduce the
        keyframes' rotations.
    """
    joints = joint_records(skeleton)
    missing = sorted(set(animation.joints) - set(joints))
    if missing:
        raise InputError(
            f"{animation.source}: joint(s) {missing} are not in the skeleton "
            f"(joints: {', '.join(sorted(joints))})"
        )
    times = np.asarray(animation.times, dtype=float)
    frame_t = np.clip(animation.frame_times, times[0], times[-1])
    per_joint: dict[str, np.ndarray] = {}
    for name in animation.joints:
        record = joints[name]
        keys = Rotation.from_matrix(
            np.stack([joint_rotation(record, key.get(name, {})) for key in animation.keyframes])
        )
        mats = None
        if animation.interpolation == "spline":
            mats = RotationSpline(times, keys)(frame_t).as_matrix()
            if not _within_limits(record, mats):
                mats = None  # overshoot past the limits: piecewise geodesic instead
        if mats is None:
            mats = Slerp(times, keys)(frame_t).as_matrix()
        per_joint[name] = mats
    return [
        {name: per_joint[name][f] for name in animation.joints} for f in range(animation.n_frames)
    ]


def _within_limits(record: Mapping[str, Any], mats: np.ndarray) -> bool:
    """Whether every rotation decomposes into angles inside the joint's limits."""
    from volpipe.joints import joint_angles

    limits = record.get("limits_deg") or {}
    if not limits or not isinstance(record.get("frame"), Mapping):
        return True
    if any(record["frame"].get(k) is None for k in ANGLES):
        return True  # a hinge without a full frame: cannot decompose, trust the keyframes
    for m in mats:
        angles = joint_angles(record, m)
        for key, lim in limits.items():
            if lim is None or key not in angles:
                continue
            if not (lim[0] - _LIMIT_TOLERANCE_DEG <= angles[key] <= lim[1] + _LIMIT_TOLERANCE_DEG):
                return False
    return True
