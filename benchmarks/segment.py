"""Accuracy of the bone segmentation over phantoms of other seeds, voxel sizes and noise levels.

For every combination of ``--seeds``, ``--voxel-scales`` and ``--snrs`` it builds the phantom's
base pose (``make_phantom(preset, seed=..., voxel_scale=..., snr=...)``), segments it from the
phantom's seeds with ``segment_bones`` (``--method``) and prints the Dice of every bone against
the true labels: mean and worst bone, and the range of segmented / true voxel counts (above 1:
over-segmented).  The last lines summarise each voxel scale over the seeds and noise levels.
Target: every bone's Dice >= 0.90 at the preset's voxel size.  Usage::

    python benchmarks/segment.py [--preset small] [--seeds 1 2 7 11] [--voxel-scales 1 1.25 1.5]
        [--snrs 20 10] [--method graphcut]
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np
import SimpleITK as sitk

from volpipe.phantom import PRESETS, make_phantom
from volpipe.segment import segment_bones


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=sorted(PRESETS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 7, 11])
    parser.add_argument("--voxel-scales", type=float, nargs="+", default=[1.0, 1.25, 1.5])
    parser.add_argument("--snrs", type=float, nargs="+", default=[20.0, 10.0])
    parser.add_argument("--method", default="graphcut", choices=["graphcut", "threshold"])
    args = parser.parse_args()

    summary: dict[float, list[tuple[float, float]]] = defaultdict(list)
    for scale in args.voxel_scales:
        for snr in args.snrs:
            for seed in args.seeds:
                phantom = make_phantom(args.preset, seed=seed, n_poses=2, snr=snr, voxel_scale=scale)
                base = phantom.base_pose
                start = time.perf_counter()
                labels = sitk.GetArrayFromImage(
                    segment_bones(phantom.images[base], phantom.skeleton, phantom.seeds, method=args.method))
                seconds = time.perf_counter() - start
                truth = sitk.GetArrayFromImage(phantom.labels[base])
                dice, ratio = {}, {}
                for name, value in phantom.skeleton.labels.items():
                    seg, true = labels == value, truth == value
                    dice[name] = 2.0 * np.sum(seg & true) / max(np.sum(seg) + np.sum(true), 1)
                    ratio[name] = np.sum(seg) / max(np.sum(true), 1)
                worst = min(dice, key=dice.get)
                mean = float(np.mean(list(dice.values())))
                summary[scale].append((mean, dice[worst]))
                spacing = phantom.images[base].GetSpacing()
                print(f"voxel_scale {scale:g} ({spacing[0]:.2f} x {spacing[1]:.2f} x {spacing[2]:.2f} mm) "
                      f"snr {snr:g} seed {seed}: Dice mean {mean:.3f}, worst {dice[worst]:.3f} ({worst}); "
                      f"voxel-count ratio {min(ratio.values()):.2f}-{max(ratio.values()):.2f}; {seconds:.1f} s",
                      flush=True)
    for scale, rows in summary.items():
        means, worsts = np.array(rows).T
        print(f"summary voxel_scale {scale:g}: mean Dice {means.min():.3f}-{means.max():.3f}, "
              f"worst bone {worsts.min():.3f} over {len(rows)} phantoms")


if __name__ == "__main__":
    main()
