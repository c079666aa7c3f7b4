"""Accuracy and time of a finished workflow run on a phantom subject, against its ground truth.

Reads ``<results>/<subject>/`` (written by ``volpipe run``) and its ``phantom/truth/`` folder and
prints: segmentation Dice per bone, registration error over each bone's voxels (mean / max, in
voxels), joint-centre errors (hinges: perpendicular to the axis), the weight store's bounds, the
reposed-vs-scan figures of the volume SSD and of the piecewise-rigid baseline, the bone Dice
budget of every pose, and the wall time of every rule from Snakemake's benchmark files.

The budget says where the reposed bone Dice is lost.  Each bone's mask is moved rigidly by its
4 x 4 transform onto the pose's grid (its signed distance, trilinear, kept below 0: the binary
form of how the workflow moves bone labels, ``deform.BONE_LABEL_INTERPOLATION``) and compared
with the pose's true labels: the true base labels by the true transforms (the ceiling that the voxel grid itself sets: a voxelised shape moved and
voxelised again), the true base labels by the registered transforms (what registration loses),
the segmented labels by the registered transforms (segmentation and registration, no blend);
beside them the volume SSD's figure from ``reposed/<pose>.json``.  Usage::

    python benchmarks/pipeline.py results/phantom
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import zarr

from volpipe import deform, evaluate
from volpipe.spatial import apply_matrix, sitk_from_matrix, voxel_points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("subject_dir", type=Path, help="<results>/<subject> of a phantom subject")
    args = parser.parse_args()
    res: Path = args.subject_dir
    truth = res / "phantom" / "truth"
    bones = json.loads((res / "bones/bones.json").read_text())["bones"]
    true_base = sitk.ReadImage(str(truth / "labels-pose0.nii.gz"))
    tb = sitk.GetArrayFromImage(true_base)
    seg = sitk.GetArrayFromImage(sitk.ReadImage(str(res / "segmentation/labels.nii.gz")))
    voxel = float(np.mean(true_base.GetSpacing()))

    seg_dice = {b: evaluate.dice(seg == v["label"], tb == v["label"]) for b, v in bones.items()}
    worst = min(seg_dice, key=seg_dice.get)
    print(f"segmentation Dice: min {seg_dice[worst]:.3f} ({worst}), mean {np.mean(list(seg_dice.values())):.3f}")

    truth_tx = json.loads((truth / "transforms.json").read_text())["poses"]
    worst_mean = worst_max = 0.0
    for pose_file in sorted((res / "registration").glob("*.json")):
        reg = json.loads(pose_file.read_text())
        pose = reg["pose"]
        for bone, entry in reg["bones"].items():
            pts = voxel_points(true_base, tb == bones[bone]["label"])
            err = np.linalg.norm(apply_matrix(np.array(entry["matrix"]), pts)
                                 - apply_matrix(np.array(truth_tx[pose][bone]), pts), axis=1) / voxel
            worst_mean, worst_max = max(worst_mean, err.mean()), max(worst_max, err.max())
            if err.mean() > 0.3 or err.max() > 0.6:
                print(f"  registration {pose} {bone}: mean {err.mean():.3f} max {err.max():.3f} voxel")
    print(f"registration error over bone voxels: worst mean {worst_mean:.3f} voxel, worst max {worst_max:.3f} voxel")

    fitted = json.loads((res / "skeleton.json").read_text())["joints"]
    true_joints = {j["name"]: j for j in json.loads((truth / "joints.json").read_text())["joints"]}
    errors = []
    for j in fitted:
        d = np.array(j["center"]) - np.array(true_joints[j["name"]]["center"])
        if j["axis"] is not None:
            a = np.array(j["axis"]) / np.linalg.norm(j["axis"])
            d = d - a * (d @ a)
        errors.append(np.linalg.norm(d))
        print(f"  joint {j['name']:12s} {j['kind']:6s} (true {true_joints[j['name']]['kind']:6s}) "
              f"centre error {errors[-1]:.2f} mm, residual {j['residual_mm']:.3f} mm")
    print(f"joint centre error: max {max(errors):.2f} mm ({max(errors) / voxel:.2f} voxel), mean {np.mean(errors):.2f} mm")

    store = zarr.open_group(str(res / "weights.zarr"), mode="r")
    w = np.asarray(store["weights"][:])
    print(f"weights: min {w.min():.3g}, max {w.max():.3g}, |sum - 1| max {np.abs(w.sum(-1) - 1).max():.2g}")

    for figure_file in sorted((res / "reposed").glob("*.json")):
        rec = json.loads(figure_file.read_text())
        for method in ("ssd", "piecewise_rigid"):
            f = rec[method]
            print(f"reposed {rec['pose']} {method:15s} ncc_smoothed {f['ncc_smoothed']:.3f}  "
                  f"body_dice {f['body_dice']:.3f}  bone_dice_mean {f.get('bone_dice_mean', float('nan')):.3f}  "
                  f"skin_distance {f['skin_distance_mm']:.2f} mm  near-joint ncc {f.get('ncc_smoothed_near_joints', float('nan')):.3f} "
                  f"(raw {f.get('ncc_near_joints', float('nan')):.3f})")

    segmented = sitk.ReadImage(str(res / "segmentation/labels.nii.gz"))
    # each bone's signed distance, once per label map (every pose and row moves the same ones)
    true_distances, segmented_distances = _distance_images(true_base, bones), _distance_images(segmented, bones)
    for figure_file in sorted((res / "reposed").glob("*.json")):
        rec = json.loads(figure_file.read_text())
        pose = rec["pose"]
        target = sitk.ReadImage(str(truth / f"labels-{pose}.nii.gz"))
        registered = {b: r["matrix"] for b, r in
                      json.loads((res / "registration" / f"{pose}.json").read_text())["bones"].items()}
        rows = {
            "voxel ceiling (true labels, true transforms)": (true_distances, truth_tx[pose]),
            "registration (true labels, registered)": (true_distances, registered),
            "segmentation + registration (rigid)": (segmented_distances, registered),
        }
        parts = [f"{name} {np.mean([_moved_dice(dist[b], v['label'], tx[b], target) for b, v in bones.items()]):.3f}"
                 for name, (dist, tx) in rows.items()]
        print(f"bone Dice budget {pose}: " + ", ".join(parts)
              + f", volume SSD {rec['ssd'].get('bone_dice_mean', float('nan')):.3f}")

    bench = res.parent / "benchmarks" / res.name
    total = 0.0
    for tsv in sorted(bench.glob("*.tsv")):
        with open(tsv) as fh:
            row = next(csv.DictReader(fh, delimiter="\t"))
        total += float(row["s"])
        print(f"  time {tsv.stem:28s} {float(row['s']):7.1f} s  (max RSS {row['max_rss']} MB)")
    print(f"sum of rule wall times: {total:.0f} s")


def _distance_images(labels: sitk.Image, bones: dict) -> dict[str, sitk.Image]:
    """Each bone's signed distance (mm, ``deform.signed_distance_mm``) on the grid of ``labels``,
    which :func:`_moved_dice` moves."""
    arr, spacing = sitk.GetArrayViewFromImage(labels), labels.GetSpacing()[::-1]
    out = {}
    for bone, v in bones.items():
        out[bone] = sitk.GetImageFromArray(deform.signed_distance_mm(arr == v["label"], spacing))
        out[bone].CopyInformation(labels)
    return out


def _moved_dice(distance: sitk.Image, value: int, matrix: list, target: sitk.Image) -> float:
    """Dice of a bone whose signed distance (:func:`_distance_images`) is moved by the base-to-pose
    ``matrix`` (4 x 4, LPS mm) onto ``target``'s grid (trilinear, kept below 0) against its label
    ``value`` there."""
    # resampling maps the pose's points back to the base
    tx = sitk_from_matrix(np.linalg.inv(np.asarray(matrix, dtype=float)))
    moved = sitk.GetArrayFromImage(sitk.Resample(distance, target, tx, sitk.sitkLinear, 1.0)) < 0.0
    return evaluate.dice(moved, sitk.GetArrayFromImage(target) == value)


if __name__ == "__main__":
    main()
