"""Benchmark of the per-voxel weight methods: time, smoothness, invariants.

    python benchmarks/weights.py --preset small
    python benchmarks/weights.py --preset paper            # 255 x 255 x 100, target <= 15 s

Uses ``volpipe.phantom.make_phantom(preset)`` when that module exists (its base-pose labels, body
and skeleton); otherwise a synthetic hand built here (16 capsule bones: palm, 5 fingers of 3
phalanges) on an oblique, anisotropic grid with a non-zero origin.

Figures printed per method: wall and CPU time of ``compute_weights`` (and wall time of
``write_weights``), the largest deviation of the weight sums from 1, the range of the weights,
the Dirichlet energy (mean over body voxels of sum_j |grad w_j|^2, mm^-2, on the 6-neighbour
stencil) and the Laplacian energy (mean over interior soft-tissue voxels of sum_j (lap w_j)^2,
mm^-4).  Both energies are lower for smoother weights; harmonic weights minimise the first one.

Contacts: each method runs with ``contacts="separate"`` (the default: no weight diffuses across
a contact of two fingers' flesh) and ``"attached"``; printed is the weight that soft tissue
carries of *unrelated* bones (neither ancestors nor descendants of its nearest bone: for a
finger's flesh, the other fingers'): its 99th percentile over the body's soft tissue, and the
share of that tissue where it exceeds 0.05 (the flesh that an unrelated bone's motion drags).

Reposing error (phantom only, it has ground-truth poses): the noise-free base scan is deformed
with ``volpipe.deform.deform_volume`` and the phantom's true bone transforms of pose 1 (and
more with ``--poses``); printed are the mean absolute intensity error inside the true pose's
body (in units of the pose's mean body intensity) and the Dice of the deformed body mask with
the pose's body mask, with the rigid nearest-bone baseline (``deform.piecewise_rigid``) next to
them.  Wall times are unreliable when other jobs share the cores: compare the CPU times too.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi
import SimpleITK as sitk

from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import grid_points, rotation_matrix
from volpipe.weights import CONTACTS, METHODS, VoxelWeights, compute_weights, write_weights

PRESETS = {"small": (96, 96, 40), "paper": (255, 255, 100)}


def synthetic_hand(size_xyz: tuple[int, int, int]) -> tuple[sitk.Image, sitk.Image, Skeleton]:
    """A capsule hand: labels, body mask and a 16-bone skeleton, on an oblique grid.

    The hand spans about 170 x 170 mm in-plane whatever the grid size; the slice spacing is
    1.6x the in-plane spacing.
    """
    nx, ny, nz = size_xyz
    h = 180.0 / nx
    image = sitk.Image(list(size_xyz), sitk.sitkUInt8)
    image.SetSpacing((h, h, 1.6 * h))
    direction = rotation_matrix(np.array([0.3, 0.2, 1.0]), np.radians(12.0))
    image.SetDirection(tuple(direction.ravel()))
    centre_index = (np.array(size_xyz) - 1) / 2.0
    image.SetOrigin(tuple(-(direction * np.array(image.GetSpacing())) @ centre_index + [4.0, -7.0, 11.0]))
    pts = grid_points(image).reshape(-1, 3)
    shift = np.array([4.0, -7.0, 11.0])
    pts = (pts - shift) @ direction  # hand frame: rotated with the grid, centred
    bones: list[Bone] = [Bone("palm", 1)]
    segments = [("palm", np.array([0.0, -60.0, 0.0]), np.array([0.0, 10.0, 0.0]), 14.0)]
    fingers = {"thumb": (-45.0, -25.0, 35.0), "index": (-27.0, 20.0, 5.0), "middle": (-9.0, 24.0, 0.0),
               "ring": (9.0, 21.0, -4.0), "little": (27.0, 15.0, -9.0)}
    lengths = (30.0, 20.0, 15.0)
    label = 2
    for finger, (x0, y0, angle) in fingers.items():
        d = np.array([np.sin(np.radians(-angle)), np.cos(np.radians(angle)), 0.0])
        d /= np.linalg.norm(d)
        start = np.array([x0, y0, 0.0])
        parent = "palm"
        for k, length in enumerate(lengths):
            name = f"{finger}_{k}"
            end = start + length * d
            segments.append((name, start + 2.5 * d, end - 2.5 * d, 4.0 - 0.7 * k))
            bones.append(Bone(name, label, parent=parent))
            parent, start, label = name, end, label + 1
    labels = np.zeros(len(pts), dtype=np.uint8)
    body = np.zeros(len(pts), dtype=bool)
    for i, (_, a, b, radius) in enumerate(segments):
        dist = _segment_distance(pts, a, b)
        body |= dist < radius + (14.0 if i == 0 else 5.0)
        labels[dist < radius] = i + 1
    shape = (nz, ny, nx)
    lab_img = sitk.GetImageFromArray(labels.reshape(shape))
    body_img = sitk.GetImageFromArray(body.reshape(shape).astype(np.uint8))
    for im in (lab_img, body_img):
        im.CopyInformation(image)
    return lab_img, body_img, Skeleton(tuple(bones), source="synthetic hand")


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def load_case(preset: str, *, synthetic: bool, n_poses: int):
    """Base-pose labels, body, skeleton, description and the phantom (None for the synthetic hand)."""
    if not synthetic:
        try:
            from volpipe.phantom import make_phantom
        except ImportError:
            synthetic = True
    if synthetic:
        lab, body, skel = synthetic_hand(PRESETS[preset])
        return lab, body, skel, "synthetic capsule hand", None
    ph = make_phantom(preset, seed=0, n_poses=n_poses + 1, snr=None, bias=0.0)
    base = ph.base_pose
    return ph.labels[base], ph.body[base], ph.skeleton, f"phantom preset {preset!r} (seed 0, noise-free)", ph


def reposing_errors(ph, deform_with: Callable[[str], sitk.Image]) -> list[tuple[float, float]]:
    """(mean |intensity error| / mean body intensity, body Dice) for every non-base pose."""
    out = []
    for pose in ph.images:
        if pose == ph.base_pose:
            continue
        moved = sitk.GetArrayFromImage(deform_with(pose))
        truth = sitk.GetArrayFromImage(ph.images[pose])
        body = sitk.GetArrayFromImage(ph.body[pose]) > 0
        scale = float(truth[body].mean())
        err = float(np.abs(moved[body] - truth[body]).mean()) / scale
        # the deformed body: voxels brighter than half the base pose's body intensity
        base = sitk.GetArrayFromImage(ph.images[ph.base_pose])
        threshold = 0.5 * float(base[sitk.GetArrayFromImage(ph.body[ph.base_pose]) > 0].mean())
        moved_body = moved > threshold
        dice = 2.0 * np.count_nonzero(moved_body & body) / (moved_body.sum() + body.sum())
        out.append((err, float(dice)))
    return out


def bone_channel(vw: VoxelWeights, j: int) -> np.ndarray:
    """Weight of bone ``j`` on the grid, shape (Z, Y, X) float64."""
    return np.sum(np.where(vw.indices == j, vw.weights, 0.0), axis=-1, dtype=np.float64)


def energies(vw: VoxelWeights, body: np.ndarray, bone: np.ndarray, spacing_zyx: np.ndarray) -> tuple[float, float]:
    """Dirichlet energy per body voxel and Laplacian energy per interior soft-tissue voxel."""
    interior = body & ~bone
    for axis in range(3):
        for shift in (1, -1):
            interior &= np.roll(body, shift, axis=axis)
    for axis in range(3):  # np.roll wraps around: the grid faces are not interior
        sl = [slice(None)] * 3
        sl[axis] = slice(0, 1)
        interior[tuple(sl)] = False
        sl[axis] = slice(-1, None)
        interior[tuple(sl)] = False
    dirichlet = 0.0
    laplace = 0.0
    for j in range(len(vw.bones)):
        w = bone_channel(vw, j)
        lap = np.zeros_like(w)
        for axis in range(3):
            h2 = spacing_zyx[axis] ** 2
            diff = np.diff(w, axis=axis)
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis] = slice(None, -1)
            hi[axis] = slice(1, None)
            both = body[tuple(lo)] & body[tuple(hi)]
            dirichlet += float(np.sum(diff[both] ** 2)) / h2
            lap += (np.roll(w, 1, axis=axis) + np.roll(w, -1, axis=axis) - 2 * w) / h2
        laplace += float(np.sum(lap[interior] ** 2))
    return dirichlet / max(int(body.sum()), 1), laplace / max(int(interior.sum()), 1)


def unrelated_weight(vw: VoxelWeights, lab: np.ndarray, body: np.ndarray, skeleton,
                     spacing_zyx: np.ndarray) -> tuple[float, float]:
    """(99th percentile, share above 0.05) over soft-tissue voxels of the weight of bones
    unrelated to the voxel's nearest bone (neither its ancestors nor its descendants)."""
    names = skeleton.names
    parent = {b.name: b.parent for b in skeleton.bones}

    def ancestors(name):
        out = set()
        while parent[name] is not None:
            name = parent[name]
            out.add(name)
        return out

    related = np.zeros((len(names), len(names)), dtype=bool)
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            related[i, j] = a == b or b in ancestors(a) or a in ancestors(b)
    index_of_label = {skeleton.labels[n]: i for i, n in enumerate(names)}
    _, nearest = ndi.distance_transform_edt(lab == 0, sampling=spacing_zyx, return_indices=True)
    near_label = lab[tuple(nearest)]
    tissue = body & (lab == 0)
    near = np.vectorize(index_of_label.get)(near_label[tissue])
    idx, w = vw.indices[tissue], vw.weights[tissue].astype(np.float64)
    unrelated = np.sum(np.where(~related[near[:, None], idx], w, 0.0), axis=1)
    return float(np.percentile(unrelated, 99)), float(np.mean(unrelated > 0.05))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--synthetic", action="store_true", help="use the synthetic capsule hand")
    parser.add_argument("--poses", type=int, default=1, help="non-base poses for the reposing error")
    parser.add_argument("--contacts", nargs="+", choices=CONTACTS, default=list(CONTACTS))
    args = parser.parse_args()
    labels, body, skeleton, source, ph = load_case(args.preset, synthetic=args.synthetic,
                                                   n_poses=args.poses)
    lab = sitk.GetArrayFromImage(labels)
    bmask = (sitk.GetArrayFromImage(body) > 0) | (lab > 0)
    spacing = np.array(labels.GetSpacing())[::-1]
    print(f"case: {source}; grid {labels.GetSize()} (x,y,z), spacing {np.round(labels.GetSpacing(), 3)} mm, "
          f"{len(skeleton.bones)} bones, {int(bmask.sum())} body voxels, {int((lab > 0).sum())} bone voxels")
    compute_weights(labels, body, skeleton, factor=8)  # warm-up: numba kernels (cached after 1st run)
    deform = None
    if ph is not None:
        try:
            from volpipe import deform
        except ImportError:
            print("reposing error: not measured (volpipe.deform not available)")
    for method, contacts in ((m, c) for m in args.methods for c in args.contacts):
        t0, c0 = time.perf_counter(), time.process_time()
        vw = compute_weights(labels, body, skeleton, method=method, contacts=contacts)
        t_compute, c_compute = time.perf_counter() - t0, time.process_time() - c0
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_weights(vw, Path(tmp) / "weights.zarr")
            t_write = time.perf_counter() - t0
        sums = vw.weights.sum(axis=-1, dtype=np.float64)
        e_dir, e_lap = energies(vw, bmask, lab > 0, spacing)
        p99, share = unrelated_weight(vw, lab, bmask, skeleton, spacing)
        print(f"{method:9s} contacts {contacts}: compute {t_compute:6.2f} s (cpu {c_compute:5.2f} s)  "
              f"write {t_write:5.2f} s  |sum-1|max {np.abs(sums - 1).max():.2e}  "
              f"range [{vw.weights.min():.3g}, {vw.weights.max():.3g}]  "
              f"dirichlet {e_dir:.5f} mm^-2  laplacian {e_lap:.6f} mm^-4  "
              f"unrelated weight p99 {p99:.3f}, above 0.05 in {100 * share:.1f} % of the tissue")
        if deform is not None:
            errs = reposing_errors(ph, lambda pose, vw=vw: deform.deform_volume(
                ph.images[ph.base_pose], vw, ph.transforms[pose], reference=ph.images[pose]).image)
            print(f"{'':9s} reposing: mean |error| {np.mean([e for e, _ in errs]):.4f} of body "
                  f"intensity, body Dice {np.mean([d for _, d in errs]):.4f}  ({len(errs)} poses)")
    if deform is not None:
        errs = reposing_errors(ph, lambda pose: deform.piecewise_rigid(
            ph.images[ph.base_pose], labels, ph.transforms[pose], reference=ph.images[pose],
            bone_labels=skeleton.labels).image)
        print(f"{'rigid':9s} reposing: mean |error| {np.mean([e for e, _ in errs]):.4f} of body "
              f"intensity, body Dice {np.mean([d for _, d in errs]):.4f}  (nearest-bone baseline)")


if __name__ == "__main__":
    main()
