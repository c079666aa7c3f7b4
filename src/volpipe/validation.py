"""Leave-one-pose-out validation of the animatable volume: joint control checked against scans.

For every pose k but the base: the joints are fitted from the other poses' registrations only
(:func:`volpipe.joints.fit_joints`), pose k's joint angles are read off its registered bone
transforms in that fit's joint frames (:func:`volpipe.joints.joint_angles`), the skeleton is posed
from those angles by forward kinematics (:func:`volpipe.kinematics.pose_bones`, the root bone at
its registered transform), and the base scan deformed by the volume SSD with those transforms is
compared with scan k (:func:`volpipe.evaluate.compare_to_scan`).  The weights' sharpness is
calibrated on the other poses only (:func:`volpipe.weights.calibrate_sharpness`), so that nothing
of scan k is used to reach it.  Three rows per pose:

* ``all_angles``: every angle as read off, with the left-out fit's joint centres and frames;
* ``within_limits``: each angle clipped to the left-out fit's limits, which is what joint control
  accepts (a hinge's abduction and twist only in a narrow band around what the other poses
  showed; every angle at most the fit's margin beyond the observed range); the degrees clipped
  are listed;
* ``registered``: pose k's own registered transforms (the reposing of ``reposed/<pose>.json``,
  with the sharpness calibrated without pose k), the reference the other two are measured against.

This is the quantitative validation that the paper (Rhee et al. 2007) did not have.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
import SimpleITK as sitk

from volpipe import deform, evaluate, joints, kinematics
from volpipe.io import SPACE
from volpipe.skeleton import Skeleton
from volpipe.spatial import apply_matrix
from volpipe.weights import VoxelWeights, calibrate_sharpness, sharpen_weights

log = logging.getLogger(__name__)

ROWS = ("all_angles", "within_limits", "registered")
"""The rows of each left-out pose (see the module docstring)."""


def reach_by_joint_angles(
    fitted: Mapping[str, Any],
    registered: Mapping[str, np.ndarray],
    *,
    root: str,
    within_limits: bool,
) -> tuple[dict[str, np.ndarray], dict[str, dict[str, float]]]:
    """The bone transforms that joint control gives for the joint angles of a registered pose.

    Parameters
    ----------
    fitted : mapping
        A ``skeleton.json`` record (:func:`volpipe.joints.fit_joints`): joints with ``parent``,
        ``child``, ``frame`` and ``limits_deg``.
    registered : mapping of str to ndarray of shape (4, 4)
        Base -> pose transform of every bone of the skeleton (LPS mm).
    root : str
        The root bone, placed at its registered transform.
    within_limits : bool
        Clip each angle to the joint's limits (what joint control accepts) or keep it as read.

    Returns
    -------
    transforms : dict of str to ndarray of shape (4, 4)
        Base -> pose transform of every bone, by forward kinematics.
    beyond : dict of str to dict of str to float
        Per joint, the degrees by which each clipped angle lay beyond its limit (signed; only the
        clipped ones, only with ``within_limits``).
    """
    missing = sorted({j[k] for j in fitted["joints"] for k in ("parent", "child")} - set(registered))
    if missing or root not in registered:
        raise ValueError(f"reach_by_joint_angles: no registered transform of {missing or [root]}")
    rotations: dict[str, np.ndarray] = {}
    beyond: dict[str, dict[str, float]] = {}
    for record in fitted["joints"]:
        relative = np.linalg.inv(registered[record["parent"]]) @ registered[record["child"]]
        angles = joints.joint_angles(record, relative)
        if within_limits:
            limits = record.get("limits_deg", {})
            clipped = {k: float(np.clip(v, *limits.get(k, (-180.0, 180.0)))) for k, v in angles.items()}
            over = {k: float(angles[k] - clipped[k]) for k in angles if clipped[k] != angles[k]}
            if over:
                beyond[record["name"]] = over
            rotations[record["name"]] = kinematics.joint_rotation(record, clipped)
        else:
            rotations[record["name"]] = kinematics.joint_rotation({**record, "limits_deg": {}}, angles)
    return kinematics.pose_bones(fitted, rotations, root=registered[root]), beyond


def leave_one_pose_out(
    base: sitk.Image,
    scans: Mapping[str, sitk.Image],
    labels: sitk.Image,
    skeleton: Skeleton,
    summaries: Mapping[str, Mapping[str, Any]],
    registrations: Mapping[str, Mapping[str, Any]],
    weights: VoxelWeights,
    *,
    base_pose: str,
    body: sitk.Image,
    priors: Mapping[str, np.ndarray] | None = None,
    true_labels: Mapping[str, sitk.Image] | None = None,
    joint_options: Mapping[str, Any] | None = None,
    blend: str = "linear",
    method: str = "scan",
    background: float = 0.0,
) -> dict[str, Any]:
    """Leave each pose out in turn, reach it by joint angles and compare with its scan.

    Parameters
    ----------
    base : SimpleITK.Image
        Base pose scan.
    scans : mapping of str to SimpleITK.Image
        Scan of every pose (the base pose's may be among them).
    labels : SimpleITK.Image
        Bone label map of the base pose.
    skeleton : Skeleton
        The bone tree.
    summaries : mapping
        Per-bone summaries (``bones/bones.json``'s ``bones``) for the joint fit.
    registrations : mapping of str to mapping of str to dict
        Per pose, per bone, the registration entry (``matrix``, ``ok``, ``reason``) of
        ``registration/<pose>.json``.
    weights : VoxelWeights
        Skinning weights as computed, before sharpening (the sharpness is calibrated here on the
        other poses, each time).
    base_pose : str
        The base pose (not left out; its registrations, the identity, stay in every fit).
    body : SimpleITK.Image
        Body mask of the base scan (tissue wins over air where the mapping folds).
    priors : mapping of str to ndarray, optional
        Joint centre priors (``fit_joints``'s), as the joints stage uses them.
    true_labels : mapping of str to SimpleITK.Image, optional
        True label map of each pose (phantoms), for bone Dice.
    joint_options : mapping, optional
        More keyword arguments of :func:`volpipe.joints.fit_joints` (the config's ``joints``).
    blend, method : str
        The volume SSD's (:func:`volpipe.deform.deform_volume`).
    background : float
        What output voxels without a pre-image hold.

    Returns
    -------
    dict
        JSON-ready: ``{"space", "base_pose", "rows", "poses": {pose: {"sharpness",
        "joints_fitted_from", "angles_beyond_limits_deg", "centroid_error_mm": {row: {"mean",
        "max", "bone"}}, "figures": {row: compare_to_scan figures}}}, "skipped": {pose:
        reason}}``; a pose is skipped where one of its bones failed to register, or where no
        other pose is left to fit the joints from.
    """
    ok = {p: {b: np.asarray(e["matrix"], dtype=float) for b, e in rec.items() if e.get("ok", True)}
          for p, rec in registrations.items()}
    complete = [p for p in ok if p != base_pose and set(ok[p]) >= set(skeleton.names)]
    out: dict[str, Any] = {"space": SPACE, "base_pose": base_pose, "rows": list(ROWS), "poses": {},
                           "skipped": {}}
    for pose in sorted(p for p in registrations if p != base_pose):
        failed = sorted(set(skeleton.names) - set(ok[pose]))
        if failed:
            out["skipped"][pose] = f"bones without a registration that passed its checks: {failed}"
            continue
        others = {p: t for p, t in ok.items() if p != pose}
        if not any(p != base_pose for p in others):
            out["skipped"][pose] = "no other pose to fit the joints from"
            continue
        if pose not in scans:
            raise ValueError(f"leave_one_pose_out: no scan of pose {pose!r}")
        calibration = [(scans[p], ok[p]) for p in complete if p != pose]
        power = calibrate_sharpness(base, weights, calibration, body=body)[0] if calibration else 1.0
        sharpened = sharpen_weights(weights, power)
        fitted = joints.fit_joints(skeleton, others, summaries, base_pose=base_pose, priors=priors,
                                   **dict(joint_options or {}))
        registered = ok[pose]
        reached = {"registered": (registered, {})}
        for row, clip in (("all_angles", False), ("within_limits", True)):
            reached[row] = reach_by_joint_angles(fitted, registered, root=skeleton.root.name, within_limits=clip)
        record: dict[str, Any] = {"sharpness": float(power), "joints_fitted_from": sorted(others),
                                  "angles_beyond_limits_deg": reached["within_limits"][1],
                                  "centroid_error_mm": {}, "figures": {}}
        scan = scans[pose]
        truth = (true_labels or {}).get(pose)
        for row in ROWS:
            transforms = reached[row][0]
            centres = np.array([apply_matrix(transforms[j["parent"]], np.asarray(j["center"], float))
                                for j in fitted["joints"]])
            moved = deform.deform_volume(base, sharpened, transforms, reference=scan, blend=blend, body=body,
                                         default=background, method=method,
                                         labels=labels if truth is not None else None,
                                         label_interpolation=deform.BONE_LABEL_INTERPOLATION)
            record["figures"][row] = evaluate.compare_to_scan(
                moved.image, scan, valid=moved.valid, reposed_labels=moved.labels, true_labels=truth,
                skeleton=skeleton, joint_centers=centres)
            if row != "registered":
                err = {b: float(np.linalg.norm((transforms[b] - registered[b])[:3]
                                               @ np.append(np.asarray(summaries[b]["centroid"], float), 1.0)))
                       for b in skeleton.names}
                worst = max(err, key=lambda b: err[b])
                record["centroid_error_mm"][row] = {"mean": float(np.mean(list(err.values()))),
                                                    "max": err[worst], "bone": worst}
        out["poses"][pose] = record
        figs = record["figures"]
        log.info("pose %s left out (sharpness %g): smoothed NCC %.4f by all angles, %.4f within limits, "
                 "%.4f registered; bone centroids %.2f mm from the registered on average",
                 pose, power, figs["all_angles"]["ncc_smoothed"], figs["within_limits"]["ncc_smoothed"],
                 figs["registered"]["ncc_smoothed"], record["centroid_error_mm"]["all_angles"]["mean"])
    return out
