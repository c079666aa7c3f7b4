"""Joint centres, axes and frames from per-bone rigid transforms (Rhee et al. 2007, eq. 2).

For a joint between ``parent`` and ``child`` and each pose ``k``, the child's motion relative to
its parent, in base-pose space, is ``M_k = inv(T_parent,k) @ T_child,k = [R_k | t_k]``.  A joint
centre ``c`` stays put: ``R_k c + t_k = c``.  Stacking ``(R_k - I) c = -t_k`` over the poses and
writing ``c = p0 + delta`` about the prior ``p0`` (:func:`prior_centre`: the child's proximal end)
gives ``(R_k - I) delta = -(R_k p0 + t_k - p0)``, solved by a truncated SVD.

Rank decision (documented thresholds)
-------------------------------------
With singular values ``s1 >= s2 >= s3`` of the stacked ``(R_k - I)`` over ``K`` moved poses, a
single rotation by ``theta`` about ``n`` has singular values ``2 sin(theta/2)`` (twice) and 0 along
``n``; for rotations about slightly different axes, ``s3 ~ sqrt(K) * rms(phi)`` where ``phi`` is
the off-axis part of each rotation (the rotation about directions other than the common axis) and
``s1 ~ sqrt(K) * rms(theta)``.  The joint is a ball (rank 3) only when both

* ``s3 >= rank_tol * s1`` (``rank_tol = 0.1``): the off-axis motion is at least a tenth of the
  motion, and
* ``s3 / sqrt(K) >= 2 sin(noise_deg / 2)`` (``noise_deg = 3``): the RMS off-axis rotation is
  larger than the rotation noise of rigid registration of a small bone (a 0.1-0.2 voxel error at
  the ends of a 10 mm phalanx is 1-2 degrees), so registration noise alone cannot make a hinge
  look like a ball.

Otherwise it is a hinge (rank 2).  By default (``exclude_twist``) the decision and the hinge axis
use the swings of the rotations (their twist about the child's long axis removed): that twist is
the least well registered rotation of a nearly axisymmetric bone and is not what tells a hinge
from a ball (unless the twist is most of the motion and more than noise: :data:`SWING_SHARE`).  If ``s1`` is below ``2 sin(min_motion_deg / 2)`` the joint did
not move (rank 0): the centre is the prior.

* rank 3: a ball joint, ``c = p0 + V S^-1 U^T b``;
* rank 2: a hinge: axis = the null-space direction ``v3``; the centre is the minimum-norm
  solution in the span of ``v1, v2``, i.e. the point of the axis closest to the prior.  With only
  two poses (one motion) every joint is a hinge.

Joint frame and angles
----------------------
Axes ``f`` (flexion), ``a`` (abduction), ``t`` (twist), orthonormal and right-handed
(``f x a = t``), in base-pose space: ``t`` points from the centre toward the child's centroid,
``f`` is the hinge axis (or, for a ball, the dominant rotation axis over the poses: the first
principal direction of the rotation vectors), ``a = t x f``.  For a hinge ``f`` is kept exact and
``t`` is orthogonalised; for a ball ``t`` is kept and ``f`` orthogonalised.  The sign of ``f`` is
chosen so that the observed flexions sum to a non-negative value.  The relative rotation
decomposes as ``R_rel = R(f, flexion) @ R(a, abduction) @ R(t, twist)`` (degrees; zeros = base
pose), see :func:`joint_angles`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from volpipe.bones import bone_ends
from volpipe.io import SPACE, InputError
from volpipe.skeleton import Skeleton
from volpipe.spatial import invert_rigid

__all__ = ["fit_joints", "joint_angles", "fit_centre", "prior_centre", "ANGLES", "SWING_SHARE", "TWIST_MOTION_DEG"]

log = logging.getLogger(__name__)

ANGLES = ("flexion", "abduction", "twist")


# ----------------------------------------------------------------------------- prior
def prior_centre(summaries: Mapping[str, Mapping[str, Any]], parent: str, child: str) -> np.ndarray:
    """Prior joint centre from the bones' oriented boxes.

    The child's proximal end (the end of the child's OBB long axis nearer the parent's OBB end
    that is nearest the child).  Rhee et al. take the end of the parent's OBB nearest the child;
    that is a good prior for a long parent (a phalanx) but not for a wide one (the palm carries
    one joint per finger, spread across its short axis), whereas the child's proximal end lies
    next to its joint for any parent shape: it sits on the child's axis, a cartilage gap and a
    head radius from the centre, so for a hinge (where only the position along the axis comes
    from the prior) its projection onto the axis is close to the true centre.

    Parameters
    ----------
    summaries : mapping
        ``volpipe.bones.bone_summaries`` output (per bone: ``centroid``, ``obb``, ``ends``).
    parent, child : str
        Bone names.

    Returns
    -------
    ndarray of shape (3,)
        LPS mm, base pose.
    """
    for name in (parent, child):
        if name not in summaries:
            raise InputError(f"bone summaries: no entry for bone {name!r}")
    parent_ends = bone_ends(summaries[parent], parent)
    child_ends = bone_ends(summaries[child], child)
    child_centroid = np.asarray(summaries[child]["centroid"], dtype=float)
    parent_end = parent_ends[int(np.argmin(np.linalg.norm(parent_ends - child_centroid, axis=1)))]
    return child_ends[int(np.argmin(np.linalg.norm(child_ends - parent_end, axis=1)))]


# ----------------------------------------------------------------------------- centre fit
SWING_SHARE = 0.5
"""The least share of the motion the swings must hold for :func:`fit_centre` to decide on them
(the twist noise of a long bone is a few degrees against tens of degrees of flexion: a share
near 1; a joint that turns the bone about its own axis leaves the swings near 0)."""
TWIST_MOTION_DEG = 15.0
"""The RMS rotation over the poses above which a twist that holds most of the motion is taken as
the joint's motion (:data:`SWING_SHARE`); below it, it may be registration noise (the twist of a
long, nearly axisymmetric bone is its least well registered rotation, off by several degrees) of a
joint that barely moved, and the swings still decide."""


def fit_centre(relatives: list[np.ndarray], prior: np.ndarray, *, rank_tol: float = 0.1,
               noise_deg: float = 3.0, min_motion_deg: float = 2.0,
               force_hinge: bool = False, bone_axis: np.ndarray | None = None) -> dict[str, Any]:
    """Least-squares centre of rotation of a list of relative rigid motions (eq. 2).

    Parameters
    ----------
    relatives : list of ndarray of shape (4, 4)
        Child motion relative to the parent per pose, ``inv(T_parent) @ T_child``.
    prior : ndarray of shape (3,)
        Prior centre ``p0`` (the solution is sought as ``p0 + delta``).
    rank_tol : float
        Relative singular-value threshold (module docstring).
    noise_deg : float
        Rotation noise of the transforms: off-axis motion below it does not make a ball joint.
    min_motion_deg : float
        Below this much motion the joint is taken as not observed (rank 0).
    force_hinge : bool
        Use at most rank 2 (the joint is known to be a hinge).
    bone_axis : ndarray of shape (3,), optional
        The child's long axis.  When given, the rank and the hinge axis are decided on the
        *swings* (each rotation with its twist about this axis removed): the twist of a long,
        nearly axisymmetric bone about its own axis is the least well registered rotation, and
        its noise would otherwise make a hinge look like a ball.  The centre is still fitted to
        the full motions.  A single motion is always a hinge about its own rotation axis.  Where
        the swings hold less than :data:`SWING_SHARE` of the motion (the largest singular value
        of the stacked swings against that of the full rotations) and the RMS rotation is above
        :data:`TWIST_MOTION_DEG`, the twist *is* the motion, not its noise, and the full
        rotations decide: a joint that turns its bone about that bone's
        own axis (forearm rotation), or a squat bone whose "long" axis from its centroid is
        across the hinge.

    Returns
    -------
    dict
        ``center`` (3,), ``axis`` (3,) or None (rank 3), ``rank``, ``singular_values`` (3,) of
        the system the rank was decided on, ``condition`` (largest over smallest singular value
        of the system solved for the centre; inf for rank 0), ``residual_mm`` (RMS of
        ``|R_k c + t_k - c|`` over the poses).
    """
    p0 = np.asarray(prior, dtype=float)
    mats = [np.asarray(m, dtype=float) for m in relatives]
    if not mats:
        return {"center": p0.copy(), "axis": None, "rank": 0, "singular_values": np.zeros(3),
                "condition": float("inf"), "residual_mm": 0.0}
    a = np.concatenate([m[:3, :3] - np.eye(3) for m in mats])
    b = np.concatenate([-(m[:3, :3] @ p0 + m[:3, 3] - p0) for m in mats])
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    s_dec, vt_dec = s, vt
    if bone_axis is not None and len(mats) > 1:  # decide the rank and hinge axis on the swings
        swings = np.concatenate([_swing(m[:3, :3], bone_axis) - np.eye(3) for m in mats])
        _, s_swing, vt_swing = np.linalg.svd(swings, full_matrices=False)
        twist_is_motion = (s_swing[0] < SWING_SHARE * s[0]
                           and s[0] / np.sqrt(len(mats)) >= 2.0 * np.sin(np.deg2rad(TWIST_MOTION_DEG) / 2.0))
        if not twist_is_motion:
            s_dec, vt_dec = s_swing, vt_swing
    # s2 >= s1 / sqrt(2) for any stack of rotations, so a moving joint has rank 2 or 3
    if s_dec[0] < 2.0 * np.sin(np.deg2rad(min_motion_deg) / 2.0):
        rank = 0
    elif (not force_hinge and s_dec[2] >= rank_tol * s_dec[0]
          and s_dec[2] / np.sqrt(len(mats)) >= 2.0 * np.sin(np.deg2rad(noise_deg) / 2.0)):
        rank = 3
    else:
        rank = 2
    axis = None
    if rank == 3:
        delta = vt.T @ ((u.T @ b) / s)
        condition = float(s[0] / s[2])
    elif rank == 2:
        axis = vt_dec[2].copy()
        basis = vt_dec[:2].T  # (3, 2): the plane perpendicular to the hinge axis
        y, *_ = np.linalg.lstsq(a @ basis, b, rcond=None)
        delta = basis @ y  # no component along the axis: the axis point closest to the prior
        sv = np.linalg.svd(a @ basis, compute_uv=False)
        condition = float(sv[0] / sv[1]) if sv[1] > 0 else float("inf")
    else:
        delta = np.zeros(3)
        condition = float("inf")
    centre = p0 + delta
    res = np.array([np.linalg.norm(m[:3, :3] @ centre + m[:3, 3] - centre) for m in mats])
    return {
        "center": centre,
        "axis": axis,
        "rank": rank,
        "singular_values": s_dec,
        "condition": condition,
        "residual_mm": float(np.sqrt(np.mean(res**2))),
    }


def _swing(r: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The swing part of rotation ``r``: ``r = swing @ twist`` with ``twist`` about ``axis``."""
    from scipy.spatial.transform import Rotation

    t = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    along = float(np.dot([x, y, z], t))
    if abs(along) < 1e-12 and abs(w) < 1e-12:  # a half turn about a perpendicular axis
        return np.asarray(r, dtype=float)
    twist = Rotation.from_quat([*(along * t), w])
    return (Rotation.from_matrix(r) * twist.inv()).as_matrix()


# ----------------------------------------------------------------------------- frames, angles
def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a 3x3 rotation."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if n < 1e-9 else np.asarray(v, dtype=float) / n


def _perpendicular(t: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[int(np.argmin(np.abs(t)))]
    return np.cross(t, helper) / np.linalg.norm(np.cross(t, helper))


def _frame(twist: np.ndarray, flexion: np.ndarray | None, *, keep_flexion: bool) -> np.ndarray:
    """Rows f, a, t: orthonormal, right-handed (f x a = t)."""
    t = _unit(twist)
    if t is None:
        t = np.array([0.0, 0.0, 1.0])
    f = None if flexion is None else _unit(flexion)
    if f is not None and abs(float(f @ t)) > 0.999:  # flexion along the bone
        if keep_flexion:
            t = _perpendicular(f)  # a hinge that turns the bone about its own axis keeps that axis
        else:
            f = None  # no usable twist direction
    if f is None:
        f = _perpendicular(t)
    if keep_flexion:
        t = _unit(t - (t @ f) * f)
    else:
        f = _unit(f - (f @ t) * t)
    a = np.cross(t, f)
    return np.array([f, a / np.linalg.norm(a), t])


def joint_angles(joint_record: Mapping[str, Any], relative: np.ndarray) -> dict[str, float]:
    """Decompose a parent-relative rotation into the joint's flexion, abduction and twist.

    Parameters
    ----------
    joint_record : mapping
        A joint of :func:`fit_joints` (needs ``frame`` with ``flexion``, ``abduction``, ``twist``).
    relative : ndarray of shape (4, 4) or (3, 3)
        ``inv(T_parent) @ T_child`` (base-pose space); only the rotation part is used.

    Returns
    -------
    dict
        ``{"flexion", "abduction", "twist"}`` in degrees, with
        ``R_rel = R(f, flexion) @ R(a, abduction) @ R(t, twist)``; abduction lies in [-90, 90].
    """
    try:
        frame = np.array([joint_record["frame"][k] for k in ANGLES], dtype=float)
    except (KeyError, TypeError) as exc:
        raise InputError(f"joint record {joint_record.get('name', '?')!r} has no usable 'frame'") from exc
    r = np.asarray(relative, dtype=float)[:3, :3]
    loc = frame @ r @ frame.T  # in the joint frame: Rx(flex) Ry(abd) Rz(twist)
    abd = np.arcsin(np.clip(loc[0, 2], -1.0, 1.0))
    flex = np.arctan2(-loc[1, 2], loc[2, 2])
    twist = np.arctan2(-loc[0, 1], loc[0, 0])
    return {"flexion": float(np.degrees(flex)), "abduction": float(np.degrees(abd)),
            "twist": float(np.degrees(twist))}


def _limits(observed: list[dict[str, float]], *, hinge: bool, margin_deg: float,
            hinge_band_deg: float) -> dict[str, list[float]]:
    out = {}
    for k in ANGLES:
        vals = [0.0] + [o[k] for o in observed]
        pad = hinge_band_deg if (hinge and k != "flexion") else margin_deg
        out[k] = [max(-180.0, min(vals) - pad), min(180.0, max(vals) + pad)]
    return out


# ----------------------------------------------------------------------------- skeleton record
def fit_joints(skeleton: Skeleton, transforms: Mapping[str, Mapping[str, np.ndarray]],
               summaries: Mapping[str, Mapping[str, Any]], *, base_pose: str,
               rank_tol: float = 0.1, noise_deg: float = 3.0, min_motion_deg: float = 2.0,
               kinds: Mapping[str, str] | None = None, margin_deg: float = 30.0,
               hinge_band_deg: float = 5.0,
               priors: Mapping[str, np.ndarray] | None = None,
               exclude_twist: bool = True) -> dict[str, Any]:
    """Fit every joint of ``skeleton`` from per-bone transforms over the poses.

    Parameters
    ----------
    skeleton : Skeleton
        Bone tree.
    transforms : mapping pose -> bone -> ndarray of shape (4, 4)
        Base -> pose transforms (LPS mm).  The base pose may be included (identity) or not; a
        bone missing from a pose (a failed registration, say) leaves that pose out of the joints
        it takes part in.
    summaries : mapping
        ``volpipe.bones.bone_summaries`` of the base pose (centroids and OBBs: the priors and the
        twist directions).
    base_pose : str
        Name of the base pose.
    rank_tol, noise_deg, min_motion_deg : float
        Rank decision (see the module docstring and :func:`fit_centre`).
    kinds : mapping of joint name to "ball" or "hinge", optional
        Known joint kinds: a "hinge" is fitted with rank at most 2; a "ball" fitted with rank < 3
        keeps kind "ball" with a note (its centre is only the point of the axis nearest the prior).
    margin_deg : float
        Widening of the observed angle ranges into limits (kept within +-180).
    hinge_band_deg : float
        Half-width added to a hinge's observed abduction and twist ranges.
    exclude_twist : bool
        Decide ball or hinge on the swings, ignoring each child's twist about its own axis (the
        least well registered rotation of a long bone); see :func:`fit_centre`.
    priors : mapping of joint name to ndarray of shape (3,), optional
        Prior centres overriding :func:`prior_centre` (``volpipe.register.joint_pivot`` gives
        the centre of the parent's articular head from the label map).

    Returns
    -------
    dict
        The skeleton.json record (see the module docstring and ``docs/architecture.md``).
    """
    kinds = dict(kinds or {})
    for j, kind in kinds.items():
        if kind not in ("ball", "hinge"):
            raise InputError(f"joint kinds: {j!r} must be 'ball' or 'hinge', not {kind!r}")
    poses = list(transforms)
    if base_pose not in poses:
        poses = [base_pose, *poses]
    joints = []
    for jt in skeleton.joints:
        rels: dict[str, np.ndarray] = {}
        for pose in poses:
            tp = transforms.get(pose, {})
            if pose == base_pose and (jt.parent not in tp or jt.child not in tp):
                rels[pose] = np.eye(4)
            elif jt.parent in tp and jt.child in tp:
                par = np.asarray(tp[jt.parent], dtype=float)
                chi = np.asarray(tp[jt.child], dtype=float)
                rels[pose] = invert_rigid(par) @ chi
        if priors is not None and jt.name in priors:
            prior = np.asarray(priors[jt.name], dtype=float).reshape(3)
        else:
            prior = prior_centre(summaries, jt.parent, jt.child)
        want = kinds.get(jt.name)
        child_centroid = np.asarray(summaries[jt.child]["centroid"], dtype=float)
        bone_axis = _unit(child_centroid - prior) if exclude_twist else None
        fit = fit_centre([m for p, m in rels.items() if p != base_pose], prior, rank_tol=rank_tol,
                         noise_deg=noise_deg, min_motion_deg=min_motion_deg,
                         force_hinge=want == "hinge", bone_axis=bone_axis)
        kind = want or ("ball" if fit["rank"] == 3 else "hinge")
        note = ""
        if fit["rank"] < 3:
            note = (f"rank {fit['rank']}: the centre is only known on a line; the point of it "
                    "closest to the prior was taken") if fit["rank"] else \
                "no motion observed: the centre is the prior"
        centre = fit["center"]
        twist_dir = child_centroid - centre
        hinge_axis = fit["axis"] if kind == "hinge" else None
        if hinge_axis is not None:
            frame = _frame(twist_dir, hinge_axis, keep_flexion=True)
        else:
            vecs = np.array([_rotvec(m[:3, :3]) for m in rels.values()])
            dominant = None
            if len(vecs) and np.linalg.norm(vecs) > 1e-9:
                dominant = np.linalg.svd(vecs, full_matrices=False)[2][0]
            if dominant is None and "obb" in summaries[jt.child]:
                dominant = np.asarray(summaries[jt.child]["obb"]["axes"], dtype=float)[1]
            frame = _frame(twist_dir, dominant, keep_flexion=False)
        record: dict[str, Any] = {"frame": dict(zip(ANGLES, frame, strict=True))}
        observed = {p: joint_angles(record, m) for p, m in rels.items()}
        if sum(o["flexion"] for o in observed.values()) < 0:
            frame = np.array([-frame[0], -frame[1], frame[2]])  # 180 deg about t: still right-handed
            record = {"frame": dict(zip(ANGLES, frame, strict=True))}
            observed = {p: joint_angles(record, m) for p, m in rels.items()}
        axis = None if kind != "hinge" or fit["axis"] is None else frame[0]
        entry = {
            "name": jt.name,
            "parent": jt.parent,
            "child": jt.child,
            "center": centre.tolist(),
            "axis": None if axis is None else axis.tolist(),
            "kind": kind,
            "residual_mm": fit["residual_mm"],
            "rank": fit["rank"],
            "condition": fit["condition"],
            "singular_values": np.asarray(fit["singular_values"]).tolist(),
            "prior": prior.tolist(),
            "poses_used": [p for p in rels if p != base_pose],
            "frame": {k: v.tolist() for k, v in zip(ANGLES, frame, strict=True)},
            "limits_deg": _limits(list(observed.values()), hinge=kind == "hinge",
                                  margin_deg=margin_deg, hinge_band_deg=hinge_band_deg),
            "observed_deg": observed,
            "note": note,
        }
        log.info("joint %s: %s rank %d, residual %.3f mm, s = %s%s", jt.name, kind, fit["rank"],
                 fit["residual_mm"], np.round(fit["singular_values"], 4), f" ({note})" if note else "")
        joints.append(entry)
    return {
        "space": SPACE,
        "base_pose": base_pose,
        "root": skeleton.root.name,
        "bones": [{"name": b.name, "label": b.label, "parent": b.parent}
                  for b in skeleton.topological()],
        "joints": joints,
    }
