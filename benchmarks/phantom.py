"""Time building (and writing) the synthetic hand phantom for each preset.

Prints, per preset: the build time of ``make_phantom`` (best of ``--repeats``), the time of
``write_phantom`` into a temporary folder, the peak resident memory of this process, the grid,
and a few figures of the result (smallest bone in voxels, measured SNR, smallest range of flexion).
Usage::

    python benchmarks/phantom.py [--presets small paper] [--poses 5] [--repeats 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from volpipe.phantom import PRESETS, make_phantom, write_phantom


def _snr(phantom) -> float:
    image = sitk.GetArrayFromImage(phantom.images[phantom.base_pose])
    body = sitk.GetArrayFromImage(phantom.body[phantom.base_pose]) > 0
    labels = sitk.GetArrayFromImage(phantom.labels[phantom.base_pose])
    air = ndimage.distance_transform_edt(~body, sampling=(1.0, 0.78, 0.78)) > 4.0
    sigma = np.sqrt(np.mean(image[air] ** 2) / 2.0)
    return float(image[body & (labels == 0)].mean() / sigma)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=sorted(PRESETS))
    parser.add_argument("--poses", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for preset in args.presets:
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            phantom = make_phantom(preset, seed=args.seed, n_poses=args.poses)
            times.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_phantom(phantom, tmp)
            t_write = time.perf_counter() - t0
        base = sitk.GetArrayFromImage(phantom.labels[phantom.base_pose])
        smallest = int(np.bincount(base.ravel(), minlength=11)[1:].min())
        rom = min(
            max(a[j]["flexion"] for a in phantom.angles.values())
            - min(a[j]["flexion"] for a in phantom.angles.values())
            for j in phantom.angles[phantom.base_pose]
        )
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(
            f"{preset:6s} grid {PRESETS[preset]} poses {args.poses}: build {min(times):.2f} s "
            f"(best of {args.repeats}), write {t_write:.2f} s, peak RSS {peak_mb:.0f} MB; "
            f"smallest bone {smallest} voxels, SNR {_snr(phantom):.1f}, min flexion range {rom:.1f} deg"
        )


if __name__ == "__main__":
    main()
