"""Speed and accuracy of the volume SSD (volpipe.deform) against one SimpleITK resample.

Builds a synthetic hand in code: 16 bones (palm + five 3-phalanx fingers) on an oblique,
anisotropic grid with a non-zero origin; flesh around the bones; top-4 softmax-of-distance
skinning weights (one-hot inside the bones); a flexed pose from joint angles through
volpipe.kinematics.  Times the full SSD (weights preparation, inverse mapping and sampling; numba
warmed up first) and, in the same run, one ``sitk.Resample`` of the same grid through a dense
``sitk.DisplacementFieldTransform`` (linear).  The SSD gets the body mask (flesh and bone) as
the workflow does (body priority where the mapping folds); ``--no-body`` times it without.

    python benchmarks/ssd.py                       # 255 x 255 x 100, in memory (--method fixed-point: the other)
    /usr/bin/time -v python benchmarks/ssd.py --shape 1024 1024 512   # chunked path (zarr + dask);
                                                      # peak memory: on a second run (numba's cache)
    python benchmarks/ssd.py --shape 512 512 256 --chunked --workdir /tmp/ssd-stores  # keeps the stores

Last line: ``ssd: <Mvox/s> Mvox/s, sitk_resample: <Mvox/s> Mvox/s, ratio: <ssd time / resample time>``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import SimpleITK as sitk
from numba import njit, prange

from volpipe import deform, kinematics
from volpipe.spatial import rotation_matrix

FINGERS = ("thumb", "index", "middle", "ring", "little")
PHALANGES = ("proximal", "middle", "distal")


# ----------------------------------------------------------------------------- synthetic hand
def hand_skeleton(extent_mm: np.ndarray, direction: np.ndarray, origin: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    """skeleton.json-like record and bone segments (start, end in physical mm) scaled to the grid."""
    ex, ey, ez = extent_mm
    zc = 0.5 * ez
    palm_a = np.array([0.25 * ex, 0.18 * ey, zc])
    palm_b = np.array([0.75 * ex, 0.18 * ey, zc])
    seg_local = [(palm_a, palm_b)]
    bones = [{"name": "palm", "label": 1, "parent": None}]
    joints = []
    lengths = np.array([0.16, 0.11, 0.08]) * ey
    for f, finger in enumerate(FINGERS):
        x = (0.2 + 0.15 * f) * ex
        start = np.array([x, 0.3 * ey, zc])
        parent = "palm"
        for p, phal in enumerate(PHALANGES):
            end = start + np.array([0.0, lengths[p], 0.0])
            name = f"{finger}_{phal}"
            bones.append({"name": name, "label": len(bones) + 1, "parent": parent})
            joints.append({"name": f"{name}_joint", "parent": parent, "child": name, "kind": "hinge",
                           "center": start - np.array([0.0, 0.02 * ey, 0.0]),
                           "frame": {"flexion": np.array([1.0, 0.0, 0.0]), "abduction": np.array([0.0, 0.0, 1.0]),
                                     "twist": np.array([0.0, 1.0, 0.0])},
                           "limits_deg": {"flexion": [-10, 100], "abduction": [-30, 30], "twist": [-20, 20]}})
            seg_local.append((start, end - np.array([0.0, 0.04 * ey, 0.0])))
            start = end
            parent = name
    to_phys = lambda v: origin + direction @ v  # noqa: E731
    for j in joints:
        j["center"] = to_phys(j["center"]).tolist()
        j["frame"] = {k: (direction @ v).tolist() for k, v in j["frame"].items()}
    seg = np.array([[to_phys(a), to_phys(b)] for a, b in seg_local])
    return {"space": "LPS-mm", "root": "palm", "bones": bones, "joints": joints}, seg[:, 0], seg[:, 1]


@njit(parallel=True, cache=True)
def _hand_block(z0, y0, x0, nz, ny, nx, to_phys, seg_a, seg_b, r_bone, r_flesh, lam, k, seed):
    """Intensity, bone indices and weights of a block of the synthetic hand (pure function of position)."""
    nb = seg_a.shape[0]
    img = np.empty((nz, ny, nx), np.float32)
    idx = np.empty((nz, ny, nx, k), np.uint8)
    wts = np.empty((nz, ny, nx, k), np.float32)
    for zz in prange(nz):
        d = np.empty(nb)
        w = np.empty(nb)
        order = np.empty(nb, np.int64)
        for yy in range(ny):
            for xx in range(nx):
                gx, gy, gz = x0 + xx, y0 + yy, z0 + zz
                p0 = to_phys[0, 0] * gx + to_phys[0, 1] * gy + to_phys[0, 2] * gz + to_phys[0, 3]
                p1 = to_phys[1, 0] * gx + to_phys[1, 1] * gy + to_phys[1, 2] * gz + to_phys[1, 3]
                p2 = to_phys[2, 0] * gx + to_phys[2, 1] * gy + to_phys[2, 2] * gz + to_phys[2, 3]
                dmin = 1e30
                jmin = 0
                for j in range(nb):
                    a0, a1, a2 = seg_a[j, 0], seg_a[j, 1], seg_a[j, 2]
                    u0, u1, u2 = seg_b[j, 0] - a0, seg_b[j, 1] - a1, seg_b[j, 2] - a2
                    t = ((p0 - a0) * u0 + (p1 - a1) * u1 + (p2 - a2) * u2) / (u0 * u0 + u1 * u1 + u2 * u2)
                    t = min(max(t, 0.0), 1.0)
                    e0, e1, e2 = p0 - a0 - t * u0, p1 - a1 - t * u1, p2 - a2 - t * u2
                    dist = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) - r_bone[j]
                    d[j] = max(dist, 0.0)
                    if dist < dmin:
                        dmin, jmin = dist, j
                # intensity: bone 250, flesh 100 with texture, air 0, hash noise (seeded)
                h = (gx * 73856093) ^ (gy * 19349663) ^ (gz * 83492791) ^ seed
                noise = ((h % 1000) / 1000.0 - 0.5) * 10.0
                if dmin <= 0.0:
                    val = 250.0
                elif dmin <= r_flesh:
                    val = 100.0 + 20.0 * math.sin(0.7 * p0) * math.cos(0.5 * p1) + 10.0 * math.sin(0.9 * p2)
                else:
                    val = 0.0
                img[zz, yy, xx] = val + noise
                if dmin <= 0.0:
                    for s in range(k):
                        idx[zz, yy, xx, s] = jmin
                        wts[zz, yy, xx, s] = 1.0 if s == 0 else 0.0
                    continue
                tot = 0.0
                # blending sharpness grows smoother away from the skin (like weights extended
                # outside the body and smoothed there)
                lam_here = lam + 0.5 * max(dmin - r_flesh, 0.0)
                for j in range(nb):
                    w[j] = math.exp(-(d[j] - max(dmin, 0.0)) / lam_here)
                order[:] = np.argsort(-w)
                for s in range(k):
                    tot += w[order[s]]
                for s in range(k):
                    v = w[order[s]] / tot
                    if v < 1e-6:
                        idx[zz, yy, xx, s] = order[0]
                        wts[zz, yy, xx, s] = 0.0
                    else:
                        idx[zz, yy, xx, s] = order[s]
                        wts[zz, yy, xx, s] = v
                t2 = 0.0
                for s in range(k):
                    t2 += wts[zz, yy, xx, s]
                for s in range(k):
                    wts[zz, yy, xx, s] = wts[zz, yy, xx, s] / t2
    return img, idx, wts


def grid_geometry(size_xyz: tuple[int, int, int]) -> dict:
    """The benchmark grid (anisotropic, oblique, non-zero origin) as a geometry record, without
    allocating it (a 1024 x 1024 x 512 image would take 512 MB before the SSD starts)."""
    d = rotation_matrix([0.0, 0.0, 1.0], math.radians(10)) @ rotation_matrix([1.0, 0.0, 0.0], math.radians(5))
    return {"size": [int(n) for n in size_xyz], "spacing": [0.6, 0.6, 1.2], "origin": [-40.0, 12.5, 30.0],
            "direction": [float(v) for v in d.ravel()]}


def index_to_physical(geometry: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.array(geometry["direction"]).reshape(3, 3) * np.array(geometry["spacing"])
    m[:3, 3] = geometry["origin"]
    return m


def hand_setup(size_xyz, flex_scale=1.0):
    geom = grid_geometry(size_xyz)
    d = np.array(geom["direction"]).reshape(3, 3)
    extent = np.array(geom["spacing"]) * (np.array(size_xyz) - 1)
    skel, seg_a, seg_b = hand_skeleton(extent, d, np.array(geom["origin"]))
    scale = extent[1] / 150.0  # bone sizes follow the hand's length
    r_bone = np.full(len(seg_a), 3.0 * scale)
    r_bone[0] = 8.0 * scale
    angles = {}
    for f, finger in enumerate(FINGERS):
        flex = (35.0, 55.0, 30.0) if finger != "thumb" else (20.0, 25.0, 15.0)
        for p, phal in enumerate(PHALANGES):
            a = {"flexion": flex_scale * flex[p] * (0.6 + 0.1 * f)}
            if p == 0:
                a["abduction"] = flex_scale * (-1) ** f * 5.0
            angles[f"{finger}_{phal}_joint"] = a
    transforms = kinematics.pose_from_angles(skel, angles)
    return geom, skel, seg_a, seg_b, r_bone, 6.0 * scale, 2.0 * scale, transforms


def build_in_memory(size_xyz, seed=0, flex_scale=1.0):
    from volpipe.weights import VoxelWeights

    geom, skel, seg_a, seg_b, r_bone, r_flesh, lam, transforms = hand_setup(size_xyz, flex_scale)
    m = index_to_physical(geom)
    nx, ny, nz = size_xyz
    img, idx, wts = _hand_block(0, 0, 0, nz, ny, nx, m, seg_a, seg_b, r_bone, r_flesh, lam, 4, seed)
    rest = sitk.GetImageFromArray(img)
    rest.SetSpacing(geom["spacing"])
    rest.SetOrigin(geom["origin"])
    rest.SetDirection(geom["direction"])
    vw = VoxelWeights(indices=idx, weights=wts, bones=[b["name"] for b in skel["bones"]],
                      geometry=geom, method="synthetic")
    return rest, vw, transforms


def timed(fn, repeats):
    best = np.inf
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def sitk_resample_time(rest: sitk.Image, repeats: int) -> float:
    """One linear resample of the grid through a dense, smooth displacement field."""
    nz, ny, nx = sitk.GetArrayViewFromImage(rest).shape
    zz, yy, xx = np.meshgrid(np.linspace(0, 1, nz), np.linspace(0, 1, ny), np.linspace(0, 1, nx), indexing="ij")
    disp = np.stack([2.0 * np.sin(3 * yy), 1.5 * np.cos(2 * xx), 0.5 * np.sin(zz)], axis=-1)
    field = sitk.GetImageFromArray(disp.astype(np.float64), isVector=True)
    field.CopyInformation(rest)
    tx = sitk.DisplacementFieldTransform(field)
    t, _ = timed(lambda: sitk.Resample(rest, rest, tx, sitk.sitkLinear, 0.0), repeats)
    cpu0 = time.process_time()
    sitk.Resample(rest, rest, tx, sitk.sitkLinear, 0.0)
    print(f"sitk.Resample CPU time: {time.process_time() - cpu0:.3f} s")
    return t


def run_in_memory(args) -> None:
    size = tuple(args.shape)
    nvox = int(np.prod(size))
    # warm-up: compile (or load from the numba cache) on a small grid
    small, vws, tws = build_in_memory((24, 24, 12))
    deform.deform_volume(small, vws, tws, method=args.method)
    t0 = time.perf_counter()
    rest, vw, transforms = build_in_memory(size, seed=args.seed, flex_scale=args.flex_scale)
    print(f"built synthetic hand {size} (x, y, z), 16 bones, top-4 weights in {time.perf_counter() - t0:.1f} s; "
          f"joint angles x{args.flex_scale:g}")
    onehot = float(np.mean(vw.weights[..., 0] >= 1 - 1e-6))
    print(f"one-hot voxels: {onehot:.3f}")
    body = None
    if not args.no_body:  # as the workflow runs it: tissue wins over air where the mapping folds
        body = sitk.GetImageFromArray((sitk.GetArrayViewFromImage(rest) > 50).astype(np.uint8))
        body.CopyInformation(rest)
    print(f"body priority: {'off' if body is None else 'on'}")
    options = dict(blend=args.blend, body=body, method=args.method)
    t_ssd, _ = timed(lambda: deform.deform_volume(rest, vw, transforms, **options), args.repeats)
    cpu0 = time.process_time()
    deform.deform_volume(rest, vw, transforms, **options)
    cpu = time.process_time() - cpu0
    res = deform.deform_volume(rest, vw, transforms, return_residual=True, **options)
    valid = sitk.GetArrayViewFromImage(res.valid) > 0
    out = sitk.GetArrayViewFromImage(res.image)
    tissue = valid & (out > 50)
    p99 = float(np.nanpercentile(res.residual_vox[tissue], 99))
    mx = float(np.nanmax(res.residual_vox[tissue]))
    print(f"ssd ({args.blend}, {args.method}): {t_ssd:.3f} s wall (best of {args.repeats}), {cpu:.3f} s CPU; "
          f"valid fraction {valid.mean():.4f}; "
          f"tissue residual p99 {p99:.4f} voxel, max {mx:.4f} voxel")
    t_sitk = sitk_resample_time(rest, args.repeats)
    print(f"sitk.Resample (DisplacementFieldTransform, linear): {t_sitk:.3f} s")
    print(f"ssd: {nvox / t_ssd / 1e6:.1f} Mvox/s, sitk_resample: {nvox / t_sitk / 1e6:.1f} Mvox/s, "
          f"ratio: {t_ssd / t_sitk:.3f}")


def run_chunked(args) -> None:
    import zarr

    from volpipe.weights import weight_store_compressors

    size = tuple(args.shape)
    nx, ny, nz = size
    nvox = int(np.prod(size))
    c, tile = deform.chunk_edges(args.method, chunks=args.chunks)  # output chunks; the stores' chunks
    geom, skel, seg_a, seg_b, r_bone, r_flesh, lam, transforms = hand_setup(size, args.flex_scale)
    m = index_to_physical(geom)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="ssd-bench-"))
    rest_p, w_p, out_p = work / "rest.zarr", work / "weights.zarr", work / "out.zarr"
    t0 = time.perf_counter()
    if not (rest_p.exists() and w_p.exists()):
        rg = zarr.open_group(store=str(rest_p), mode="w", zarr_format=3)
        zr = rg.create_array("0", shape=(nz, ny, nx), dtype=np.float32, chunks=(tile,) * 3, fill_value=0)
        wg = zarr.open_group(store=str(w_p), mode="w", zarr_format=3)
        zi = wg.create_array("indices", shape=(nz, ny, nx, 4), dtype=np.uint8, chunks=(tile,) * 3 + (4,), fill_value=0,
                             compressors=weight_store_compressors("indices"))  # as the weights stage writes them
        zw = wg.create_array("weights", shape=(nz, ny, nx, 4), dtype=np.float32, chunks=(tile,) * 3 + (4,), fill_value=0,
                             compressors=weight_store_compressors("weights"))
        for z0 in range(0, nz, tile):
            for y0 in range(0, ny, tile):
                for x0 in range(0, nx, tile):
                    bz, by, bx = min(tile, nz - z0), min(tile, ny - y0), min(tile, nx - x0)
                    img, idx, wts = _hand_block(z0, y0, x0, bz, by, bx, m, seg_a, seg_b, r_bone, r_flesh,
                                                lam, 4, args.seed)
                    zr[z0:z0 + bz, y0:y0 + by, x0:x0 + bx] = img
                    zi[z0:z0 + bz, y0:y0 + by, x0:x0 + bx] = idx
                    zw[z0:z0 + bz, y0:y0 + by, x0:x0 + bx] = wts
        deform._write_ome_attrs(rg, geom, name="rest")
        wg.attrs.update({"space": "LPS-mm", "bones": [b["name"] for b in skel["bones"]], "geometry": geom,
                         "max_influences": 4, "method": "synthetic"})
    rg = zarr.open_group(store=str(rest_p), mode="r+")
    if not args.no_body and "labels/body/0" not in rg:  # the body mask, as the workflow writes it
        labels = rg.require_group("labels")
        body_group = labels.create_group("body")
        zb = body_group.create_array("0", shape=(nz, ny, nx), dtype=np.uint8, chunks=(tile,) * 3, fill_value=0)
        for z0 in range(0, nz, tile):
            for y0 in range(0, ny, tile):
                zb[z0:z0 + tile, y0:y0 + tile] = (np.asarray(rg["0"][z0:z0 + tile, y0:y0 + tile]) > 50).astype(np.uint8)
        deform._write_ome_attrs(body_group, geom, name="body", label=True)
        labels.attrs["ome"] = {"version": "0.5", "labels": ["body"]}
    print(f"synthetic stores {size} in {work} ready in {time.perf_counter() - t0:.1f} s; "
          f"body priority: {'off' if args.no_body else 'on'}")
    # warm-up: the block kernels on a tiny chunked run (compiled there on a first run, which then
    # counts in the peak memory: numba caches them, so measure on a second run)
    from volpipe.weights import write_weights

    small, vws, tws = build_in_memory((24, 24, 12))
    with tempfile.TemporaryDirectory() as warm:
        deform.deform_chunked(deform.write_volume_zarr(small, Path(warm) / "r.zarr", chunks=16),
                              write_weights(vws, Path(warm) / "w.zarr", chunks=16), tws, Path(warm) / "o.zarr",
                              chunks=16, blend=args.blend, method=args.method)
    t = time.perf_counter()
    deform.deform_chunked(rest_p, w_p, transforms, out_p, chunks=c, body=not args.no_body, blend=args.blend,
                          method=args.method)
    t_ssd = time.perf_counter() - t
    valid = zarr.open_group(store=str(out_p), mode="r")["labels/valid/0"]
    frac = float(np.mean([np.mean(valid[z0:z0 + c]) for z0 in range(0, nz, c)]))
    print(f"chunked ssd ({args.blend}, {args.method}): {t_ssd:.1f} s, valid fraction {frac:.4f}")
    print(f"ssd: {nvox / t_ssd / 1e6:.1f} Mvox/s, sitk_resample: n/a Mvox/s, ratio: n/a")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shape", type=int, nargs=3, default=[255, 255, 100], metavar=("X", "Y", "Z"))
    ap.add_argument("--blend", choices=deform.BLENDS, default="linear")
    ap.add_argument("--method", choices=deform.METHODS, default="scan",
                    help="how the pre-images are found (deform_volume's and deform_chunked's method)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunked", action="store_true", help="use the zarr/dask path (default above 64 Mvox)")
    ap.add_argument("--chunks", type=int, default=None,
                    help="output chunk edge of the chunked path (default: the method's, deform.chunk_edges: 128 for "
                         "scan, 64 for fixed-point); the stores are chunked at its tile edge")
    ap.add_argument("--workdir", default=None, help="folder for the chunked stores (kept)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flex-scale", type=float, default=1.0,
                    help="scale of the pose's joint angles (1: MCP/PIP/DIP up to 35/55/30 deg)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-body", action="store_true",
                    help="without the body mask (no body priority; the workflow passes one)")
    args = ap.parse_args(argv)
    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    if args.chunked or np.prod(args.shape) > 64 * 2**20:
        import dask

        # dask's threaded scheduler would run as many blocks at once as the machine has cores: as
        # many as --threads, as the workflow's rule does with its threads
        with dask.config.set(num_workers=args.threads):
            run_chunked(args)
    else:
        run_in_memory(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
