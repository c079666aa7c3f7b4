"""Speed of volpipe.render against VTK's vtkFixedPointVolumeRayCastMapper, measured in one run.

A 256^3 synthetic volume (soft-tissue ellipsoid, three bright "bones", noise; anisotropic
spacing, oblique direction; fixed seed) is rendered at 512 x 512 with the same camera, transfer
function, step, shading and thread count by both renderers on the same cores, for every
transfer-function preset (the ``mri-*`` presets on an MRI-like volume, the ``ct-*`` presets on
the same anatomy in Hounsfield units) and for maximum-intensity projection.

What is timed, on both sides (wall clock, ``time.perf_counter``):

- *first*: one frame of a volume never seen before.  volpipe: ``render(image)``, preparation
  (block min/max, percentile sample) included.  VTK: the first ``Render()`` of a new pipeline,
  which includes its gradient-normal encoding and min-max volume.
- *repeat*: another view of a volume already rendered.  volpipe: ``render(prepared_volume)``
  (window, opacity table, empty-space grid, ray casting, conversion to uint8).  VTK: a further
  ``Render()`` after a tiny ``Azimuth`` so the image is not cached (shading tables, ray casting,
  drawing the image into the offscreen window); its encoded normals and min-max volume are
  reused.  This is the figure the issue's target is about.

Rounds interleave the two renderers so that load from other processes affects both; each figure
is the best of its ``rounds * repeats`` timings, with the median alongside.  The machine's load
average is printed at the start and the end.  SSIM is the grey-level SSIM of the two first
frames.  Usage::

    python benchmarks/render.py [--size 256] [--pixels 512] [--transfer all] [--rounds 3]
                                [--repeats 3] [--step 0.5] [--projection orthographic]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numba
import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from skimage.metrics import structural_similarity

from volpipe.render import TRANSFER_PRESETS, Camera, prepare_volume, render, render_vtk


def synthetic_volume(n: int, *, seed: int = 0, modality: str = "mri") -> sitk.Image:
    """An n^3 MRI-like (or CT-like, in HU) volume with anisotropic spacing, an oblique direction
    and an origin."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n, dtype=np.float32),) * 3, indexing="ij")
    body = ((x / 0.8) ** 2 + (y / 0.55) ** 2 + (z / 0.9) ** 2) < 1.0
    vol = np.where(body, 0.45, 0.0).astype(np.float32)
    for cx, cy in ((-0.35, 0.0), (0.0, 0.1), (0.35, 0.0)):
        vol[((x - cx) ** 2 + (y - cy) ** 2 < 0.12**2) & (np.abs(z) < 0.7)] = 0.9
    vol = ndimage.gaussian_filter(vol, 1.5)
    if modality == "mri":
        vol = np.clip(vol + rng.normal(0, 0.03, vol.shape).astype(np.float32), 0, None) * 1000
    elif modality == "ct":  # air -1000 HU, soft tissue 40 HU, bone 1000 HU, 20 HU noise
        vol = np.interp(vol, [0.0, 0.45, 0.9], [-1000.0, 40.0, 1000.0]).astype(np.float32)
        vol += rng.normal(0, 20.0, vol.shape).astype(np.float32)
    else:
        raise ValueError(f"modality must be 'mri' or 'ct', not {modality!r}")
    img = sitk.GetImageFromArray(vol.astype(np.float32))
    img.SetSpacing((0.9, 1.0, 1.1))
    img.SetOrigin((-120.0, -130.0, 40.0))
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    img.SetDirection((c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
    return img


def _load() -> str:
    return "load average " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="volume edge (voxels)")
    parser.add_argument("--pixels", type=int, default=512, help="image edge (pixels)")
    parser.add_argument("--transfer", default="all",
                        help="comma-separated presets, 'all' (default: every preset and MIP); "
                             "'mip' for maximum-intensity projection")
    parser.add_argument("--step", type=float, default=0.5, help="sample distance (mm)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved measurement rounds")
    parser.add_argument("--repeats", type=int, default=3, help="repeat renders per round")
    parser.add_argument("--projection", default="orthographic")
    args = parser.parse_args()

    cases = [*TRANSFER_PRESETS, "mip"] if args.transfer == "all" else args.transfer.split(",")
    camera = Camera(azimuth=30.0, elevation=15.0, projection=args.projection)
    size = (args.pixels, args.pixels)
    threads = numba.get_num_threads()
    print(f"volume {args.size}^3, image {args.pixels}^2, step {args.step} mm, {args.projection}, "
          f"threads {threads} (numba and VTK); {_load()}")
    images = {m: synthetic_volume(args.size, modality=m) for m in ("mri", "ct")}
    render(synthetic_volume(16), camera=camera, size=size)  # compile (or load cached kernels)

    rows = []
    for case in cases:
        mode = "mip" if case == "mip" else "composite"
        transfer = "mri-skin" if case == "mip" else case  # MIP uses only its window
        image = images["ct" if transfer.startswith("ct-") else "mri"]
        opts = dict(transfer=transfer, mode=mode, size=size, step_mm=args.step)
        rec: dict[str, list[float]] = {"new": [], "prepared": [], "vtk_first": [], "vtk_again": []}
        for _ in range(args.rounds):
            start = time.perf_counter()
            rgb = render(image, camera=camera, **opts)
            rec["new"].append(time.perf_counter() - start)
            volume = prepare_volume(image)
            for k in range(args.repeats):
                orbit = Camera(azimuth=30.0 + 1e-3 * (k + 1), elevation=15.0,
                               projection=args.projection)
                start = time.perf_counter()
                render(volume, camera=orbit, **opts)
                rec["prepared"].append(time.perf_counter() - start)
            try:
                ref, times = render_vtk(image, camera=camera, threads=threads,
                                        repeats=1 + args.repeats, **opts)
            except (ImportError, RuntimeError) as exc:
                print(f"VTK unavailable ({exc}); volpipe {case}: {min(rec['new']):.3f} s")
                return
            rec["vtk_first"].append(times[0])
            rec["vtk_again"].extend(times[1:])
        grey = [im.astype(float).mean(axis=-1) for im in (rgb, ref)]
        ssim = structural_similarity(grey[0], grey[1], data_range=255)
        rows.append((case, rec, ssim))
        best = {k: min(v) for k, v in rec.items()}
        print(f"{case:<16} first: volpipe {best['new']:.3f} VTK {best['vtk_first']:.3f} | "
              f"repeat: volpipe {best['prepared']:.3f} (median "
              f"{statistics.median(rec['prepared']):.3f}) VTK {best['vtk_again']:.3f} (median "
              f"{statistics.median(rec['vtk_again']):.3f}) ratio {best['prepared'] / best['vtk_again']:.2f}"
              f" | SSIM {ssim:.3f}", flush=True)

    print(f"-- best-of wall times (s); ratio = volpipe / VTK; {_load()}")
    print(f"{'case':<16} {'vp first':>9} {'VTK first':>9} {'ratio':>6}  {'vp repeat':>9} "
          f"{'VTK repeat':>10} {'ratio':>6}  {'SSIM':>5}")
    for case, rec, ssim in rows:
        b = {k: min(v) for k, v in rec.items()}
        print(f"{case:<16} {b['new']:9.3f} {b['vtk_first']:9.3f} {b['new'] / b['vtk_first']:6.2f}"
              f"  {b['prepared']:9.3f} {b['vtk_again']:10.3f} "
              f"{b['prepared'] / b['vtk_again']:6.2f}  {ssim:5.3f}")


if __name__ == "__main__":
    main()
