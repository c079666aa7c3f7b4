"""Leave-one-pose-out validation of the animatable volume on a finished workflow run.

For every pose k but the base: fit the joints from the registrations of the other poses only,
read pose k's joint angles off its registered bone transforms (in the left-out fit's joint frames),
pose the skeleton by forward kinematics from those angles (the root bone at its registered
transform), deform the base scan with the volume SSD and compare with the scan of pose k.  Two
rows: ``all angles`` (the left-out skeleton's geometry: centres and frames) and ``angles within
limits`` (each angle clipped to the left-out fit's limits, which is what joint control accepts: a
hinge's abduction and twist only within a narrow band around what the other poses showed, every
angle at most ``margin_deg`` beyond the observed range; the angles beyond are printed).  The third
row is the direct reposing with pose k's own registered transforms.  The weights' sharpness is
calibrated again without pose k (:func:`volpipe.weights.calibrate_sharpness` on the other poses),
so that nothing of pose k's scan is used to reach it.  Usage::

    python benchmarks/leave_one_out.py results/phantom
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import zarr

from volpipe import deform, evaluate, joints, kinematics
from volpipe.io import read_image, read_json
from volpipe.register import joint_pivot
from volpipe.segment import air_level, body_mask
from volpipe.skeleton import read_skeleton
from volpipe.weights import calibrate_sharpness, compute_weights, read_weights, sharpen_weights


def _within_limits(record: dict, angles: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """The joint's angles clipped to its limits (what joint control can reach), and the degrees
    beyond the limit of those that were clipped (angle name -> degrees)."""
    reachable, beyond = {}, {}
    for name, value in angles.items():
        if record["frame"].get(name) is None:
            continue
        lo, hi = record.get("limits_deg", {}).get(name, (-180.0, 180.0))
        reachable[name] = float(np.clip(value, lo, hi))
        if reachable[name] != value:
            beyond[name] = value - reachable[name]
    return reachable, beyond


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("subject_dir", type=Path)
    args = parser.parse_args()
    res: Path = args.subject_dir
    skel = read_skeleton(res / "phantom/skeleton.yaml")
    summaries = read_json(res / "bones/bones.json")["bones"]
    labels = read_image(res / "segmentation/labels.nii.gz", pixel_type=sitk.sitkUInt16)
    priors = {j.name: joint_pivot(labels, skel.bone(j.parent).label, skel.bone(j.child).label)
              for j in skel.joints}
    registrations = {}
    for path in sorted((res / "registration").glob("*.json")):
        rec = read_json(path)
        registrations[rec["pose"]] = {b: np.array(e["matrix"]) for b, e in rec["bones"].items() if e["ok"]}
    base_pose = read_json(res / "skeleton.json")["base_pose"]
    base = read_image(res / f"phantom/poses/{base_pose}.nii.gz")
    stored = read_weights(res / "weights.zarr")
    body = body_mask(base)
    # the weights before the calibration, computed again as compute_weights did (sharpening is not
    # undone exactly: a soft-tissue voxel it pushed to the floor has lost its second weight)
    contacts = zarr.open_group(str(res / "weights.zarr"), mode="r").attrs.get("contacts", "separate")
    with np.load(res / "model/surface-weights.npz") as data:
        points, values = (data["points"], data["weights"]) if len(data["points"]) else (None, None)
    computed = compute_weights(labels, body, skel, method=stored.method, surface_points=points,
                               surface_weights=values, max_influences=stored.max_influences, contacts=contacts)
    background = air_level(base, body)  # as repose_scan: what voxels without a pre-image hold
    scans = {p: read_image(res / f"phantom/poses/{p}.nii.gz") for p in registrations}
    for pose in registrations:
        if pose == base_pose:
            continue
        others = {p: t for p, t in registrations.items() if p != pose}
        power, _ = calibrate_sharpness(base, computed, [(scans[p], others[p]) for p in others if p != base_pose],
                                       body=body)
        weights = sharpen_weights(computed, power)
        print(f"{pose} sharpness calibrated without it: {power:g} (all poses: {stored.sharpness:g})")
        fitted = joints.fit_joints(skel, others, summaries, base_pose=base_pose, priors=priors)
        target = registrations[pose]
        unlimited, limited, clipped = {}, {}, []
        for rec in fitted["joints"]:
            rel = np.linalg.inv(target[rec["parent"]]) @ target[rec["child"]]
            angles = joints.joint_angles(rec, rel)
            unlimited[rec["name"]] = kinematics.joint_rotation({**rec, "limits_deg": {}}, angles)
            reachable, beyond = _within_limits(rec, angles)
            clipped += [f"{rec['name']} {k} {d:+.1f}" for k, d in beyond.items()]
            limited[rec["name"]] = kinematics.joint_rotation(rec, reachable)
        print(f"{pose} angles beyond the left-out fit's limits (degrees): {', '.join(clipped) or 'none'}")
        scan = scans[pose]
        truth = read_image(res / f"phantom/truth/labels-{pose}.nii.gz", pixel_type=sitk.sitkUInt16)
        for name, rotations in (("all angles", unlimited), ("angles within limits", limited), ("registered", None)):
            transforms = (target if rotations is None
                          else kinematics.pose_bones(fitted, rotations, root=target[skel.root.name]))
            moved = deform.deform_volume(base, weights, transforms, reference=scan, body=body,
                                         default=background)
            moved_labels = deform.deform_labels(labels, weights, transforms, reference=scan, body=body,
                                                interpolation=deform.BONE_LABEL_INTERPOLATION)
            f = evaluate.compare_to_scan(moved.image, scan, valid=moved.valid, reposed_labels=moved_labels,
                                         true_labels=truth, skeleton=skel)
            line = (f"{pose} {name:20s} ncc_smoothed {f['ncc_smoothed']:.3f}  body_dice {f['body_dice']:.3f}  "
                    f"bone_dice_mean {f['bone_dice_mean']:.3f}  skin_distance {f['skin_distance_mm']:.2f} mm")
            if rotations is not None:
                err = {b: float(np.linalg.norm((transforms[b] - target[b])[:3]
                                               @ np.append(summaries[b]["centroid"], 1.0))) for b in target}
                worst = max(err, key=err.get)
                line += (f"  bone centroids vs registered: mean {np.mean(list(err.values())):.2f} mm, "
                         f"max {err[worst]:.2f} mm ({worst})")
            print(line, flush=True)


if __name__ == "__main__":
    main()
