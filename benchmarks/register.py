"""Accuracy and time of per-bone rigid registration and joint fitting on the synthetic phantom.

For every pose but the base pose and every bone, prints the error of the registered transform
against the phantom's truth over the bone's base-pose voxels (distance between ``T_est x`` and
``T_true x``, in voxel units: mm divided by the mean spacing; mean and max), the quality check and
the wall time, the anatomical check's figures (joint dislocation in mm, overlap with other bones in
%) and whether the quality check got it right: a bone-pose with a max error over 1 voxel is a
failure that the check must flag (``MISSED`` if it did not), one within the targets must pass
(``FALSE ALARM`` if flagged); then the joint-fit errors (ball: centre distance; hinge: distance perpendicular to
the true axis, and the axis angle), all in voxels.  Targets: mean <= 0.3 and max <= 0.6 voxel at
every pose, <= 5 s per bone and pose, centre error <= 1 voxel.  Times are wall clock and process
(CPU) time per bone, the latter being the honest figure on a machine shared with other jobs.  Usage::

    python benchmarks/register.py [--preset small] [--seed 0] [--poses 5] [--threads 1] [--dilate-mm 2.5]
        [--snr 20] [--bias 0.15] [--voxel-scale 1]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import SimpleITK as sitk

from volpipe.joints import fit_joints
from volpipe.phantom import make_phantom
from volpipe.register import register_pose
from volpipe.spatial import apply_matrix, voxel_points


def _summaries(labels: sitk.Image, skeleton):
    try:
        from volpipe.bones import bone_summaries
    except ImportError:  # until volpipe.bones lands: centroid and principal-axis ends
        lab = sitk.GetArrayFromImage(labels)
        out = {}
        for b in skeleton.bones:
            pts = voxel_points(labels, lab == b.label)
            c = pts.mean(axis=0)
            axis = np.linalg.svd(pts - c, full_matrices=False)[2][0]
            proj = (pts - c) @ axis
            out[b.name] = {"centroid": c, "ends": [c + proj.min() * axis, c + proj.max() * axis]}
        return out
    return bone_summaries(labels, skeleton)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--poses", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--dilate-mm", type=float, default=2.5, help="dilation of each bone's region")
    parser.add_argument("--snr", type=float, default=20.0, help="phantom signal-to-noise ratio (0: noise-free)")
    parser.add_argument("--bias", type=float, default=0.15, help="phantom bias-field half range")
    parser.add_argument("--voxel-scale", type=float, default=1.0, help="phantom voxel size factor")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(args.threads)

    t0 = time.perf_counter()
    ph = make_phantom(args.preset, seed=args.seed, n_poses=args.poses, snr=args.snr or None,
                      bias=args.bias, voxel_scale=args.voxel_scale)
    print(f"phantom {args.preset} seed {args.seed} snr {args.snr:g} bias {args.bias:g} voxel scale "
          f"{args.voxel_scale:g}, dilate {args.dilate_mm:g} mm: {time.perf_counter() - t0:.1f} s")
    base = ph.images[ph.base_pose]
    labels = ph.labels[ph.base_pose]
    lab = sitk.GetArrayFromImage(labels)
    mean_spacing = float(np.mean(base.GetSpacing()))
    summaries = _summaries(labels, ph.skeleton)
    estimates: dict[str, dict[str, np.ndarray]] = {}
    worst_mean = worst_max = worst_time = worst_cpu = 0.0
    failed = missed = false_alarms = 0
    print(f"{'pose':6s} {'bone':16s} {'mean':>6s} {'max':>6s} {'wall s':>7s} {'cpu s':>6s} {'ncc':>6s} "
          f"{'disl mm':>7s} {'ovl %':>5s} ok")
    for pose in ph.images:
        if pose == ph.base_pose:
            continue
        t = time.perf_counter()
        res = register_pose(base, ph.images[pose], labels, ph.skeleton, summaries=summaries,
                            dilate_mm=args.dilate_mm,
                            threads=args.threads)
        total = time.perf_counter() - t
        estimates[pose] = {b: r.matrix for b, r in res.items() if r.ok}
        for bone, r in res.items():
            pts = voxel_points(base, lab == ph.skeleton.bone(bone).label)
            err = np.linalg.norm(apply_matrix(r.matrix, pts) - apply_matrix(ph.transforms[pose][bone], pts),
                                 axis=1) / mean_spacing
            worst_mean, worst_max = max(worst_mean, err.mean()), max(worst_max, err.max())
            cpu = r.details.get("cpu_seconds", float("nan"))
            worst_time, worst_cpu = max(worst_time, r.seconds), max(worst_cpu, cpu)
            failed += not r.ok
            bad, good = err.max() > 1.0, err.mean() <= 0.3 and err.max() <= 0.6
            missed += bad and r.ok
            false_alarms += good and not r.ok
            verdict = " MISSED" if bad and r.ok else " FALSE ALARM" if good and not r.ok else ""
            print(f"{pose:6s} {bone:16s} {err.mean():6.3f} {err.max():6.3f} {r.seconds:7.2f} "
                  f"{cpu:6.2f} {r.ncc:6.3f} {r.details.get('dislocation_mm', float('nan')):7.2f} "
                  f"{100 * r.details.get('overlap', float('nan')):5.1f} "
                  f"{'yes' if r.ok else 'NO: ' + r.reason}{verdict}")
        print(f"{pose:6s} {'(all bones)':16s} {'':6s} {'':6s} {total:7.2f}")
    print(f"worst bone-pose error: mean {worst_mean:.3f} voxel, max {worst_max:.3f} voxel "
          f"(targets 0.3 / 0.6); slowest bone-pose {worst_time:.2f} s wall, {worst_cpu:.2f} s CPU "
          f"(target 5); "
          f"failed checks {failed} (missed failures {missed}, false alarms {false_alarms})")

    record = fit_joints(ph.skeleton, estimates, summaries, base_pose=ph.base_pose)
    truth = {j["name"]: j for j in ph.joints}
    print(f"{'joint':12s} {'kind':6s} {'rank':>4s} {'centre err':>10s} {'axis deg':>8s} {'resid mm':>8s}"
          "  s3/s1 (true transforms)")
    true_rec = fit_joints(ph.skeleton, ph.transforms, summaries, base_pose=ph.base_pose)
    true_ratio = {j["name"]: j["singular_values"][2] / j["singular_values"][0] for j in true_rec["joints"]}
    for j in record["joints"]:
        tj = truth[j["name"]]
        d = np.asarray(j["center"]) - np.asarray(tj["center"])
        axis_deg = float("nan")
        if tj["axis"] is not None:
            a = np.asarray(tj["axis"]) / np.linalg.norm(tj["axis"])
            d = d - (d @ a) * a
            if j["axis"] is not None:
                axis_deg = float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(a, j["axis"])))))))
        print(f"{j['name']:12s} {j['kind']:6s} {j['rank']:4d} {np.linalg.norm(d) / mean_spacing:10.3f} "
              f"{axis_deg:8.2f} {j['residual_mm']:8.3f}  {j['singular_values'][2] / j['singular_values'][0]:.3f} "
              f"({true_ratio[j['name']]:.3f})  (true {tj['kind']})")


if __name__ == "__main__":
    main()
