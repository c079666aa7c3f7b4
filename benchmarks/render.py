"""Speed of volpipe.render against VTK's vtkFixedPointVolumeRayCastMapper, measured in one run.

A 256^3 synthetic MRI-like volume (soft-tissue ellipsoid, bright "bones", noise; fixed seed) is
rendered at 512 x 512 with the same camera, transfer function, step and shading by both
renderers on the same cores.  Prints each time, the ratio, and the grey-level SSIM of the two
images.  Usage::

    python benchmarks/render.py [--size 256] [--pixels 512] [--transfer mri-skin] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from skimage.metrics import structural_similarity

from volpipe.render import Camera, prepare_volume, render, render_vtk


def synthetic_volume(n: int, *, seed: int = 0) -> sitk.Image:
    """An n^3 MRI-like volume with anisotropic spacing, an oblique direction and an origin."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n, dtype=np.float32),) * 3, indexing="ij")
    body = ((x / 0.8) ** 2 + (y / 0.55) ** 2 + (z / 0.9) ** 2) < 1.0
    vol = np.where(body, 0.45, 0.0).astype(np.float32)
    for cx, cy in ((-0.35, 0.0), (0.0, 0.1), (0.35, 0.0)):
        vol[((x - cx) ** 2 + (y - cy) ** 2 < 0.12**2) & (np.abs(z) < 0.7)] = 0.9
    vol = ndimage.gaussian_filter(vol, 1.5) + rng.normal(0, 0.03, vol.shape).astype(np.float32)
    img = sitk.GetImageFromArray(np.clip(vol, 0, None) * 1000)
    img.SetSpacing((0.9, 1.0, 1.1))
    img.SetOrigin((-120.0, -130.0, 40.0))
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    img.SetDirection((c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
    return img


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="volume edge (voxels)")
    parser.add_argument("--pixels", type=int, default=512, help="image edge (pixels)")
    parser.add_argument("--transfer", default="mri-skin")
    parser.add_argument("--step", type=float, default=0.5, help="sample distance (mm)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved measurement rounds")
    parser.add_argument("--projection", default="orthographic")
    args = parser.parse_args()

    image = synthetic_volume(args.size)
    camera = Camera(azimuth=30.0, elevation=15.0, projection=args.projection)
    orbit = Camera(azimuth=30.001, elevation=15.0, projection=args.projection)
    size = (args.pixels, args.pixels)
    opts = dict(transfer=args.transfer, size=size, step_mm=args.step)
    threads = numba.get_num_threads()
    print(f"volume {args.size}^3, image {args.pixels}^2, transfer {args.transfer}, "
          f"step {args.step} mm, {args.projection}, threads {threads} (numba and VTK)")

    render(synthetic_volume(16), camera=camera, **opts)  # compile (or load the cached kernels)
    results: dict[str, dict[str, list[float]]] = {}
    ssim = []
    for _ in range(args.rounds):
        for clock_name, clock in (("wall", time.perf_counter), ("cpu", time.process_time)):
            rec = results.setdefault(clock_name, {})
            # one frame of a volume never seen before: everything included
            start = clock()
            rgb = render(image, camera=camera, **opts)
            rec.setdefault("new", []).append(clock() - start)
            # another view of an already prepared volume (VTK's repeated renders likewise
            # reuse its gradients and min-max blocks)
            volume = prepare_volume(image)
            start = clock()
            render(volume, camera=orbit, **opts)
            rec.setdefault("prepared", []).append(clock() - start)
            try:
                ref, times = render_vtk(image, camera=camera, threads=threads, repeats=3,
                                        clock=clock, **opts)
            except (ImportError, RuntimeError) as exc:
                print(f"VTK unavailable ({exc}); volpipe {statistics.median(rec['new']):.3f} s")
                return
            rec.setdefault("vtk_first", []).append(times[0])
            rec.setdefault("vtk_again", []).append(statistics.median(times[1:]))
            grey = [im.astype(float).mean(axis=-1) for im in (rgb, ref)]
            ssim.append(structural_similarity(grey[0], grey[1], data_range=255))

    labels = {
        "new": "volpipe.render, new volume",
        "prepared": "volpipe.render, prepared volume, new view",
        "vtk_first": "VTK fixed-point, first render",
        "vtk_again": "VTK fixed-point, repeated render",
    }
    for clock_name, rec in results.items():
        print(f"-- {clock_name} time (cpu: all threads of this process)")
        med = {}
        for key, label in labels.items():
            med[key] = statistics.median(rec[key])
            values = ", ".join(f"{v:.3f}" for v in rec[key])
            print(f"{label:<44}: {med[key]:.3f} s (median; {values})")
        print(f"ratio volpipe new / VTK first            : {med['new'] / med['vtk_first']:.2f}")
        print(f"ratio volpipe prepared / VTK repeated    : {med['prepared'] / med['vtk_again']:.2f}")
        print(f"ratio volpipe new / VTK repeated         : {med['new'] / med['vtk_again']:.2f}")
    print(f"grey SSIM volpipe vs VTK                 : {statistics.median(ssim):.3f}")


if __name__ == "__main__":
    main()
