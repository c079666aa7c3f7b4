"""Per-bone rigid registration of the base-pose scan to every other pose (Rhee et al. 2007, sec. 4).

For each bone and pose a rigid transform minimises the mean squared intensity difference between
the base scan (fixed) and the pose scan (moving) over the bone's *representative volume*: its
label in the base pose, dilated by ``dilate_mm``.  Because the base scan is the fixed image, the
SimpleITK transform maps base-pose physical points to pose physical points, which is volpipe's
4x4 convention (:func:`volpipe.spatial.matrix_from_sitk`).

Initialisation is automatic:

1. the root bone starts from a whole-body registration (all bones' dilated labels, after a
   centred moments initialisation), and from the identity; the better final metric wins;
2. every other bone, in topological order, starts from its registered parent's transform composed
   with the best rotations about the prior joint centre (:func:`joint_pivot`: the centre of the
   parent's articular head on the child's axis) found by a coarse grid search over flexion/abduction (and, if needed, twist) angles up to
   ``search_deg``, scored with the mean-squares metric on smoothed images.

Reproducibility: the metric sampling uses a fixed seed (``SetMetricSamplingPercentage(p, seed)``)
and every registration runs with a pinned number of threads (``threads``, through
``ImageRegistrationMethod.SetNumberOfThreads``; default: the SimpleITK global default, which the
workflow pins with ``sitk.ProcessObject_SetGlobalDefaultNumberOfThreads``); with the same inputs, seed and thread count the
results are identical bit for bit.  The final metric and NCC are recomputed deterministically over
all voxels of the bone's region at full resolution.

Regions: a bone's region is its label dilated by ``dilate_mm``, less the voxels nearer to another
bone (:func:`nearest_bone`), so that neighbouring bones, which move differently, never share
voxels and a wide dilation does not pull a bone towards its neighbours.

Accuracy: after the ITK levels, every final candidate is polished (:func:`_polish`) on both scans
smoothed by an isotropic Gaussian of 0.75 times the finest voxel spacing (anti-aliasing: linear
interpolation of under-sampled thin structures such as a sub-voxel cortex biased the minimum by up
to half a voxel on small bones; the same width in mm along every axis, so that a bone that turned
between the scans is smoothed alike in both),
with cubic B-spline sampling of the pose scan and Tukey-biweight re-weighting of the voxels (soft
tissue that does not follow the bone drops out).

Quality check (``ok``/``reason``): a registration fails when less than 90 % of the bone's region
maps inside the pose scan, when the NCC inside the region is under ``min_ncc``, when the final
metric is significantly above the initial one (by more than 3 paired standard errors over the
region's voxels: within that the two cannot be told apart, and the noise of a scan can put the
optimum a little above a start that is already on it), or when the final metric exceeds ``max_self_ratio`` times the
base *self-similarity* of the region (the mean squared difference of the base scan with itself
shifted by one voxel, i.e. the residual of a one-voxel misregistration plus the noise).  Intensity
alone cannot catch a bone registered onto a neighbour that looks alike (a phalanx onto the next
finger's), so :func:`register_pose` adds an anatomical check (:func:`check_anatomy`): the joint
prior moved with the bone and with its parent must stay within ``max_dislocation`` times the
prior's distance to the bone (at least the bone's radius), and at most ``max_overlap`` of the bone's voxels may lie more than a
voxel deep inside a bone registered before it that passed.  The anatomical check also chooses
among the candidates of a bone, so a failure it flags is one that no candidate could avoid.
Where every result fails and scores worse than the initial transform (the smoothed levels can
pull the optimiser off a start already at the optimum), the initial transform is kept if it
passes these checks: a registration never ends significantly worse than it began.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from volpipe.io import SPACE, InputError, same_geometry
from volpipe.skeleton import Skeleton
from volpipe.spatial import (
    apply_matrix,
    index_to_physical_matrix,
    invert_rigid,
    matrix_from_sitk,
    physical_to_index_matrix,
    rigid_matrix,
    rotation_matrix,
    voxel_points,
)

__all__ = [
    "BoneRegistration",
    "register_pose",
    "register_bone",
    "registration_record",
    "check_anatomy",
    "region_similarity",
    "dilate_mask",
    "nearest_bone",
    "joint_pivot",
]

log = logging.getLogger(__name__)

_OPTIMIZERS = ("lbfgs2", "gradient")


@dataclass(frozen=True)
class BoneRegistration:
    """The rigid registration of one bone between the base pose and one pose.

    Attributes
    ----------
    matrix : ndarray of shape (4, 4)
        Base -> pose, LPS mm.
    metric : float
        Final mean squared intensity difference over the bone's region (all voxels, full
        resolution, linear interpolation of the pose scan).
    initial_metric : float
        The same at the starting transform.
    ok : bool
        Whether the registration passed the quality check.
    reason : str
        ``""`` or why the check failed.
    iterations : int
        Optimiser iterations over all levels (and all tried starts).
    ncc, initial_ncc : float
        Normalised cross-correlation inside the region, final and at the start.
    seconds : float
        Wall time of the registration (:func:`register_pose`: including the initialisation).
    details : dict
        Diagnostics: ``self_similarity``, ``inside`` (fraction of the region inside the pose
        scan), ``starts_tried``, and from :func:`register_pose` ``cpu_seconds`` (process time).
    """

    matrix: np.ndarray
    metric: float
    initial_metric: float
    ok: bool
    reason: str
    iterations: int
    ncc: float = float("nan")
    initial_ncc: float = float("nan")
    seconds: float = 0.0
    details: dict[str, Any] = field(default_factory=dict, compare=False)


# ----------------------------------------------------------------------------- masks, sampling
def dilate_mask(mask: np.ndarray, spacing_xyz: tuple[float, ...] | np.ndarray, radius_mm: float) -> np.ndarray:
    """Dilate a boolean mask by ``radius_mm`` in physical distance (anisotropic spacing aware).

    Parameters
    ----------
    mask : ndarray of bool, shape (Z, Y, X)
    spacing_xyz : sequence of 3 floats
        Voxel spacing in SimpleITK order (x, y, z), mm.
    radius_mm : float
        Dilation radius; 0 returns a copy.

    Returns
    -------
    ndarray of bool, shape (Z, Y, X)
    """
    m = np.asarray(mask, dtype=bool)
    if radius_mm <= 0 or not m.any():
        return m.copy()
    spacing_zyx = np.asarray(spacing_xyz, dtype=float)[::-1]
    pad = np.ceil(radius_mm / spacing_zyx).astype(int) + 1
    nz = np.argwhere(m)
    lo = np.maximum(nz.min(axis=0) - pad, 0)
    hi = np.minimum(nz.max(axis=0) + pad + 1, m.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    dist = ndimage.distance_transform_edt(~m[box], sampling=spacing_zyx)
    out = np.zeros_like(m)
    out[box] = dist <= radius_mm
    return out


def nearest_bone(labels: np.ndarray, spacing_xyz: tuple[float, ...] | np.ndarray, *,
                 margin_mm: float) -> np.ndarray:
    """The label of the nearest bone voxel for every voxel within ``margin_mm`` of a bone.

    Parameters
    ----------
    labels : ndarray of int, shape (Z, Y, X)
        Bone label map (0 = no bone).
    spacing_xyz : sequence of 3 floats
        Voxel spacing in SimpleITK order (x, y, z), mm.
    margin_mm : float
        Voxels farther than this from every bone get 0 (only the bones' bounding box, grown by
        the margin, is computed).

    Returns
    -------
    ndarray of the labels' dtype, shape (Z, Y, X)
        The label of the bone whose voxels are nearest (physical distance); a bone's own voxels
        keep their label.  This partitions the bones' dilated regions: a voxel of the gap between
        two bones goes to the nearer one.
    """
    lab = np.asarray(labels)
    out = np.zeros_like(lab)
    if not lab.any():
        return out
    spacing_zyx = np.asarray(spacing_xyz, dtype=float)[::-1]
    box = _crop_box(lab > 0, int(np.max(np.ceil(margin_mm / spacing_zyx))) + 1)
    sub = lab[box]
    dist, idx = ndimage.distance_transform_edt(sub == 0, sampling=spacing_zyx, return_indices=True)
    near = sub[tuple(idx)]
    out[box] = np.where(dist <= margin_mm, near, 0)
    return out


class _Region:
    """Physical points of a base-pose region with the base intensities there."""

    def __init__(self, base_array: np.ndarray, base: sitk.Image, mask: np.ndarray,
                 *, max_points: int | None = None, seed: int = 0) -> None:
        zyx = np.argwhere(mask)
        if max_points is not None and len(zyx) > max_points:
            rng = np.random.default_rng(seed)
            zyx = zyx[np.sort(rng.choice(len(zyx), max_points, replace=False))]
        self.zyx = zyx
        self.points = apply_matrix(index_to_physical_matrix(base), zyx[:, ::-1].astype(float))
        self.values = base_array[tuple(zyx.T)].astype(float)


def _sample(array: np.ndarray, index_from_physical: np.ndarray, points: np.ndarray, *,
            order: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Interpolation of ``array`` ([z, y, x]) at physical ``points`` (..., 3).

    ``order`` 1: linear interpolation of the voxel values (nearest edge value outside); 3:
    cubic B-spline interpolation, ``array`` holding the B-spline coefficients
    (``ndimage.spline_filter(..., order=3, mode="mirror")``).  Returns the values and a boolean
    "inside the grid" array.
    """
    idx = apply_matrix(index_from_physical, points)[..., ::-1]  # (..., 3) as z, y, x
    shape = np.asarray(array.shape, dtype=float)
    inside = np.all((idx >= -0.5) & (idx <= shape - 0.5), axis=-1)
    flat = idx.reshape(-1, 3).T
    vals = ndimage.map_coordinates(array, flat, order=order, mode="nearest" if order == 1 else "mirror",
                                   prefilter=False)
    return vals.reshape(idx.shape[:-1]), inside


def _scores(region: _Region, pose_array: np.ndarray, index_from_physical: np.ndarray,
            matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean squared difference, NCC and inside fraction of the region for each 4x4 matrix.

    ``matrices`` has shape (K, 4, 4); returns three arrays of shape (K,).  Points mapped outside
    the pose grid are left out of the metric; a candidate with no point inside scores +inf.
    """
    pts = np.einsum("kij,nj->kni", matrices[:, :3, :3], region.points) + matrices[:, None, :3, 3]
    vals, inside = _sample(pose_array, index_from_physical, pts)
    n_in = inside.sum(axis=1)
    frac = n_in / max(len(region.values), 1)
    base = np.broadcast_to(region.values, vals.shape)
    w = inside.astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        msd = np.where(n_in > 0, (w * (vals - base) ** 2).sum(axis=1) / n_in, np.inf)
        mb = (w * base).sum(axis=1) / n_in
        mv = (w * vals).sum(axis=1) / n_in
        db = (base - mb[:, None]) * w
        dv = (vals - mv[:, None]) * w
        ncc = (db * dv).sum(axis=1) / np.sqrt((db**2).sum(axis=1) * (dv**2).sum(axis=1))
    return msd, np.nan_to_num(ncc, nan=0.0), frac


def region_similarity(base: sitk.Image, pose: sitk.Image, mask: np.ndarray,
                      matrix: np.ndarray | None = None) -> dict[str, float]:
    """Similarity of the base scan and the pose scan mapped by ``matrix`` over a base region.

    Parameters
    ----------
    base, pose : SimpleITK.Image
        Scans (any grids).
    mask : ndarray of bool, shape (Z, Y, X) of ``base``
        Region, in the base pose.
    matrix : ndarray of shape (4, 4), optional
        Base -> pose; identity (the unregistered state) when omitted.

    Returns
    -------
    dict
        ``{"msd": mean squared difference, "ncc": normalised cross-correlation,
        "inside": fraction of the region mapped inside the pose grid}``.
    """
    m = np.eye(4) if matrix is None else np.asarray(matrix, dtype=float)
    base_array = sitk.GetArrayViewFromImage(base).astype(np.float32)
    pose_array = sitk.GetArrayViewFromImage(pose).astype(np.float32)
    region = _Region(base_array, base, np.asarray(mask, dtype=bool))
    msd, ncc, frac = _scores(region, pose_array, physical_to_index_matrix(pose), m[None])
    return {"msd": float(msd[0]), "ncc": float(ncc[0]), "inside": float(frac[0])}


def _self_similarity(base_array: np.ndarray, mask: np.ndarray) -> float:
    """Mean over the three axes of the MSD between the base and itself shifted by one voxel."""
    vals = []
    for axis in range(3):
        a = np.moveaxis(base_array, axis, 0)
        m = np.moveaxis(mask, axis, 0)
        both = m[1:] | m[:-1]
        if both.any():
            vals.append(float(np.mean((a[1:][both] - a[:-1][both]) ** 2)))
    return float(np.mean(vals)) if vals else 0.0


# ----------------------------------------------------------------------------- one bone
def _versor_from_matrix(matrix: np.ndarray, center: np.ndarray) -> sitk.VersorRigid3DTransform:
    """A centred VersorRigid3DTransform equal to the rigid 4x4 ``matrix``."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=float)[:3, :3])
    r = u @ vt
    if np.linalg.det(r) < 0:
        raise InputError("initial transform is not a rotation (it mirrors)")
    c = np.asarray(center, dtype=float)
    tx = sitk.VersorRigid3DTransform()
    tx.SetCenter(tuple(float(v) for v in c))
    tx.SetMatrix(tuple(float(v) for v in r.ravel()), 1e-6)
    # x -> R (x - c) + c + t  ==  R x + m  =>  t = m - c + R c
    t = np.asarray(matrix, dtype=float)[:3, 3] - c + r @ c
    tx.SetTranslation(tuple(float(v) for v in t))
    return tx


def _pyramid(levels: tuple[int, ...], n_voxels: int, *, min_voxels: int = 300) -> tuple[list[int], list[float]]:
    """Shrink factors and smoothing sigmas (voxels) per level.

    Level ``l`` smooths with sigma ``l / 2`` voxels (0 at 1) and shrinks by ``l`` only where that
    keeps at least ``min_voxels`` of the region; small bones are registered on smoothed
    full-resolution images instead, which keeps the capture range of the coarse levels.
    """
    shrinks = [int(lv) if n_voxels / float(lv) ** 3 >= min_voxels else 1 for lv in levels]
    sigmas = [0.5 * lv if lv > 1 else 0.0 for lv in levels]
    return shrinks, sigmas


def _crop_box(mask: np.ndarray, margin: int) -> tuple[slice, slice, slice]:
    nz = np.argwhere(mask)
    lo = np.maximum(nz.min(axis=0) - margin, 0)
    hi = np.minimum(nz.max(axis=0) + margin + 1, mask.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))  # type: ignore[return-value]


def _crop(image: sitk.Image, box: tuple[slice, slice, slice]) -> sitk.Image:
    """Region of ``image`` for a [z, y, x] box, keeping its physical placement."""
    index = [box[2].start, box[1].start, box[0].start]
    size = [box[2].stop - box[2].start, box[1].stop - box[1].start, box[0].stop - box[0].start]
    return sitk.RegionOfInterest(image, size, index)


def _run_registration(base: sitk.Image, pose: sitk.Image, mask: np.ndarray, *, initial: np.ndarray,
                      center: np.ndarray, levels: tuple[int, ...], sampling: float, seed: int,
                      optimizer: str, iterations: int, threads: int | None) -> tuple[np.ndarray, int]:
    """One SimpleITK rigid registration; returns (4x4 matrix, iterations over all levels)."""
    shrinks, sigmas = _pyramid(levels, int(mask.sum()))
    box = _crop_box(mask, 2 * max(max(shrinks), int(np.ceil(2 * max(sigmas)))) + 2)
    fixed = _crop(base, box)
    mask_img = sitk.GetImageFromArray(mask[box].astype(np.uint8))
    mask_img.CopyInformation(fixed)

    reg = sitk.ImageRegistrationMethod()
    reg.SetNumberOfThreads(int(threads) if threads else sitk.ProcessObject.GetGlobalDefaultNumberOfThreads())
    reg.SetMetricAsMeanSquares()
    reg.SetMetricFixedMask(mask_img)
    if sampling < 1.0:
        reg.SetMetricSamplingStrategy(reg.RANDOM)
        reg.SetMetricSamplingPercentage(float(sampling), int(seed))
    else:
        reg.SetMetricSamplingStrategy(reg.NONE)
    reg.SetInterpolator(sitk.sitkLinear)
    if optimizer == "lbfgs2":
        reg.SetOptimizerAsLBFGS2(solutionAccuracy=1e-6, numberOfIterations=int(iterations),
                                 deltaConvergenceDistance=5, deltaConvergenceTolerance=1e-7)
    else:
        reg.SetOptimizerAsRegularStepGradientDescent(
            learningRate=1.0, minStep=1e-4, numberOfIterations=int(iterations),
            relaxationFactor=0.6, gradientMagnitudeTolerance=1e-8)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel(shrinks)
    reg.SetSmoothingSigmasPerLevel(sigmas)
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(_versor_from_matrix(initial, center), inPlace=False)
    count = [0]
    reg.AddCommand(sitk.sitkIterationEvent, lambda: count.__setitem__(0, count[0] + 1))
    try:
        with _itk_warnings_off():
            out = reg.Execute(fixed, pose)
    except RuntimeError as exc:  # e.g. all samples mapped outside the moving image
        log.warning("registration failed to run: %s", str(exc).strip().splitlines()[-1])
        return np.asarray(initial, dtype=float).copy(), count[0]
    if reg.GetMetricNumberOfValidPoints() == 0:
        log.debug("registration ended with the bone's region outside the pose scan (%d iterations)", count[0])
    return matrix_from_sitk(out), count[0]


@contextlib.contextmanager
def _itk_warnings_off() -> Iterator[None]:
    """ITK's warnings off for the block (SimpleITK's global switch, restored after it).

    LBFGS2's line search, and the screening of the rotation search's starts, probe transforms
    that carry the bone's region out of the pose scan; ITK then prints a warning to standard
    error for each evaluation ("No valid points were found during metric evaluation",
    "Variation in any parameter won't change a voxel position"), some hundred and fifty for a
    single start, while the search backtracks and goes on.  Nothing is lost by silencing them:
    every result is judged afterwards on the region's fraction inside the pose scan, its metric
    and its NCC (:func:`_check`), and a run that ends outside is logged."""
    shown = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        yield
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(shown)


def _polish(region: _Region, ctx: _Context, matrix: np.ndarray, center: np.ndarray, *,
            sigma_vox: float = 0.75, robust: bool = True, gain: bool = True, rounds: int = 4,
            max_iterations: int = 60, tol_mm: float = 1e-3) -> np.ndarray:
    """Minimise the full-resolution metric of ``region`` from ``matrix`` on anti-aliased scans.

    Three things bias the minimum of the plain metric (linear interpolation of the raw pose
    scan, every voxel weighted alike) by tenths of a voxel, or more than half a voxel with a
    wide region:

    - the ITK optimisers stop early on the kinks that linear interpolation puts into the
      metric (line-search failures);
    - thin high-contrast structures (a cortex thinner than a voxel, sharp edges) are
      under-sampled, so linear interpolation of the pose scan between its voxels does not
      reproduce what the base scan shows at its voxel centres; the mismatch depends on the
      sub-voxel phase of the motion and pulls the minimum towards grid-aligned positions;
    - the region around the bone holds soft tissue (and, when wide, skin and air) that does
      not move rigidly with the bone: it slides, creases and is pulled by the neighbours;
    - the receive-coil sensitivity (bias field) is fixed in the scanner, so a bone that moves
      changes brightness, unevenly over its length.

    So the polish works on both scans smoothed by an isotropic Gaussian of ``sigma_vox`` times
    the finest spacing of the two scans (which band-limits them to the sampling grid; isotropic in
    mm, because with anisotropic voxels a Gaussian of so many voxels per axis is itself
    anisotropic, and it no longer matches between the scans once the bone has turned), samples
    the pose scan with cubic B-splines, and, with ``robust``, weights the voxels by Tukey's biweight of their residual (cut-off
    4.685 robust standard deviations, from the median absolute deviation), re-weighted over
    ``rounds`` rounds (iteratively re-weighted least squares): voxels that do not follow the
    bone drop out.  With ``gain``, the base values are multiplied by a gain linear in space over
    the region (4 parameters, estimated with the motion), which absorbs a smooth bias field.
    Each round runs damped Gauss-Newton (Levenberg-Marquardt) steps on the
    residuals ``I_pose(T x) - I_base(x)`` over every voxel of the region (pose-scan gradient
    from Gaussian derivative filters), each accepted only if the weighted metric decreases.  The
    step is a small rotation about the moved bone centre plus a translation; rotation is scaled
    by the region's radius of gyration so that both parts are in mm.  ``sigma_vox = 0`` polishes
    the raw scans (linear interpolation).
    """
    gyration = float(np.sqrt(np.mean(np.sum((region.points - center) ** 2, axis=1)))) or 1.0
    base_s, coeffs, grad, order = ctx.polish_arrays(sigma_vox)
    values = base_s[tuple(region.zyx.T)].astype(float)
    a = ctx.pose_index[:3, :3]
    weights = np.ones(len(values))
    # intensity model: the base value times a gain that is linear in space over the region
    basis = np.concatenate([np.ones((len(values), 1)),
                            (region.points - region.points.mean(axis=0)) / gyration], axis=1)
    n_gain = basis.shape[1] if gain else 0
    gain_params = np.zeros(n_gain)
    if gain:
        gain_params[0] = 1.0

    def model(q: np.ndarray) -> np.ndarray:
        return values * (basis @ q) if gain else values

    def evaluate(m: np.ndarray, q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        y = apply_matrix(m, region.points)
        vals, inside = _sample(coeffs, ctx.pose_index, y, order=order)
        r = np.where(inside, vals - model(q), 0.0)
        w = weights * inside
        ok = inside.mean() >= 0.9 and w.sum() > 0
        cost = float(np.sum(w * r**2) / np.sum(w)) if ok else float("inf")
        return cost, r, y, inside

    m = np.asarray(matrix, dtype=float)
    q = gain_params
    for _ in range(max(1, rounds) if robust else 1):
        if robust:
            _, r, _, inside = evaluate(m, q)
            if not inside.any():
                break
            res_in = r[inside]
            scale = 1.4826 * float(np.median(np.abs(res_in - np.median(res_in))))
            cut = 4.685 * max(scale, 1e-12)
            weights = np.where(np.abs(r) < cut, (1.0 - (r / cut) ** 2) ** 2, 0.0)
        cost, r, y, inside = evaluate(m, q)
        lam = 1e-3
        for _ in range(max_iterations):
            if not np.isfinite(cost):
                break
            sw = np.sqrt(weights * inside)
            g_idx = np.stack([_sample(grad[k], ctx.pose_index, y)[0] for k in range(3)], axis=-1)
            g = (g_idx @ a) * sw[:, None]  # weighted physical gradient, zero outside the grid
            c = apply_matrix(m, center)
            cols = [np.cross(y - c, g) / gyration, g]
            if gain:
                cols.append(-(values * sw)[:, None] * basis)
            jac = np.concatenate(cols, axis=1)
            hess = jac.T @ jac
            rhs = jac.T @ (r * sw)
            improved = False
            for _ in range(8):
                try:
                    step = -np.linalg.solve(hess + lam * np.diag(np.diag(hess) + 1e-12), rhs)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                w = step[:3] / gyration
                angle = float(np.linalg.norm(w))
                rot = rotation_matrix(w / angle, angle) if angle > 1e-12 else np.eye(3)
                trial = rigid_matrix(rot, step[3:6], center=c) @ m
                trial_q = q + step[6:]
                t_cost, t_r, t_y, t_in = evaluate(trial, trial_q)
                if t_cost < cost:
                    m, q, cost, r, y, inside = trial, trial_q, t_cost, t_r, t_y, t_in
                    lam = max(lam / 3.0, 1e-7)
                    improved = True
                    break
                lam *= 4.0
            if not improved or float(np.linalg.norm(step[:6])) < tol_mm:
                break
    return m


def _voxel_sigma(image: sitk.Image, sigma_mm: float) -> np.ndarray:
    """Per array axis (z, y, x), in voxels, the sigma of a Gaussian of ``sigma_mm`` mm on ``image``'s grid."""
    return sigma_mm / np.asarray(image.GetSpacing())[::-1]


@dataclass
class _Context:
    """Arrays shared by the registrations of one pose (made once per pose)."""

    base: sitk.Image
    pose: sitk.Image
    base_array: np.ndarray
    pose_array: np.ndarray
    pose_index: np.ndarray
    smooth_base: np.ndarray | None = None
    smooth_pose: np.ndarray | None = None
    gradient: np.ndarray | None = None
    polish_cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray, int]] = field(default_factory=dict)

    @classmethod
    def make(cls, base: sitk.Image, pose: sitk.Image) -> _Context:
        return cls(base, pose, sitk.GetArrayFromImage(base).astype(np.float32),
                   sitk.GetArrayFromImage(pose).astype(np.float32), physical_to_index_matrix(pose))

    def smoothed(self, sigma_mm: float) -> tuple[np.ndarray, np.ndarray]:
        if self.smooth_base is None:
            self.smooth_base = ndimage.gaussian_filter(self.base_array, _voxel_sigma(self.base, sigma_mm))
            self.smooth_pose = ndimage.gaussian_filter(self.pose_array, _voxel_sigma(self.pose, sigma_mm))
        return self.smooth_base, self.smooth_pose  # type: ignore[return-value]

    def polish_arrays(self, sigma_vox: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Scans for :func:`_polish`, made once per ``sigma_vox``.

        Returns the base scan smoothed by an isotropic Gaussian of ``sigma_vox`` times the finest
        spacing of the two scans (in mm), the pose scan smoothed alike as cubic B-spline
        coefficients, its gradient per voxel index (shape
        (3, Z, Y, X), x/y/z, Gaussian derivative filters) and the interpolation order (3); with
        ``sigma_vox <= 0``: the raw scans, the central-difference gradient and order 1.
        """
        key = float(sigma_vox)
        if key not in self.polish_cache:
            if key <= 0:
                self.polish_cache[key] = (self.base_array, self.pose_array, self.pose_gradient(), 1)
            else:
                sigma_mm = key * min(*self.base.GetSpacing(), *self.pose.GetSpacing())
                pose_sigma = _voxel_sigma(self.pose, sigma_mm)
                base_s = ndimage.gaussian_filter(self.base_array, _voxel_sigma(self.base, sigma_mm)).astype(np.float32)
                pose_s = ndimage.gaussian_filter(self.pose_array, pose_sigma)
                coeffs = ndimage.spline_filter(pose_s, order=3, mode="mirror", output=np.float32)
                grad = np.stack([ndimage.gaussian_filter(self.pose_array, pose_sigma, order=o)
                                 for o in ((0, 0, 1), (0, 1, 0), (1, 0, 0))]).astype(np.float32)
                self.polish_cache[key] = (base_s, coeffs, grad, 3)
        return self.polish_cache[key]

    def pose_gradient(self) -> np.ndarray:
        """Central-difference gradient of the pose scan per voxel index, shape (3, Z, Y, X), x/y/z."""
        if self.gradient is None:
            gz, gy, gx = np.gradient(self.pose_array)
            self.gradient = np.stack([gx, gy, gz]).astype(np.float32)
        return self.gradient


def _check(msd: float, ncc: float, frac: float, self_msd: float, *, rose_from: float | None,
           min_ncc: float, max_self_ratio: float) -> str:
    if frac < 0.9:
        return f"only {100 * frac:.0f}% of the bone's region maps inside the pose scan"
    if not np.isfinite(msd):
        return "the metric is not finite"
    if ncc < min_ncc:
        return f"NCC inside the bone {ncc:.2f} < {min_ncc:.2f}"
    if rose_from is not None:  # significantly above the initial metric
        return f"the metric rose from {rose_from:.4g} to {msd:.4g}"
    if self_msd > 0 and msd > max_self_ratio * self_msd:
        return (f"final metric {msd:.4g} is {msd / self_msd:.1f}x the base self-similarity "
                f"{self_msd:.4g} (limit {max_self_ratio:g}x)")
    return ""


def _max_shift(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance (mm) between the images of ``points`` under two transforms."""
    return float(np.max(np.linalg.norm(apply_matrix(a, points) - apply_matrix(b, points), axis=1)))


def _differs(region: _Region, ctx: _Context, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the metric of ``a`` exceeds that of ``b`` by more than 3 paired standard errors."""
    ra = _sample(ctx.pose_array, ctx.pose_index, apply_matrix(a, region.points))[0] - region.values
    rb = _sample(ctx.pose_array, ctx.pose_index, apply_matrix(b, region.points))[0] - region.values
    d = ra**2 - rb**2
    return float(d.mean()) > 3.0 * float(d.std()) / np.sqrt(len(d))


def _twist_deg(parent: np.ndarray, matrix: np.ndarray, axis: np.ndarray) -> float:
    """Twist (degrees) about unit ``axis`` of the rotation of ``matrix`` relative to ``parent``."""
    from scipy.spatial.transform import Rotation

    rel = (invert_rigid(parent) @ matrix)[:3, :3]
    x, y, z, w = Rotation.from_matrix(rel).as_quat()
    return float(np.degrees(2.0 * np.arctan2(np.dot([x, y, z], axis), w)))


def _register(ctx: _Context, mask: np.ndarray, starts: list[np.ndarray], *, center: np.ndarray,
              levels: tuple[int, ...], sampling: float, seed: int, optimizer: str, iterations: int,
              threads: int | None, min_ncc: float, max_self_ratio: float,
              initial: np.ndarray | None = None, polish: bool = True,
              keep: int = 3,
              twist: tuple[np.ndarray, np.ndarray] | None = None,
              extra_check: Callable[[np.ndarray], tuple[str, dict[str, float]]] | None = None,
              ) -> BoneRegistration:
    """Register from the best starts, keep the lowest final metric among those passing the check.

    With several starts, each is first registered over the coarse levels only; the ``keep`` best
    distinct results (more than 0.2 mm apart somewhere in the region) by the exact metric go on
    to the finest level and the polish; with ``extra_check``, only those that pass it (unless
    none does), and if every final result then fails its check, the starts that pass
    ``extra_check`` go to the finest level directly (the smoothed coarse levels can pull a good
    start onto a neighbour that looks alike).  ``twist = (parent matrix, bone axis)`` breaks
    ties between final results whose metrics do not differ significantly by the least twist
    about the bone's axis relative to the parent.  ``extra_check(matrix) -> (reason, figures)``
    adds to the quality check of each final result (:func:`_anatomical_check`); its figures go
    to ``details``.  If every final result fails and scores worse than ``initial`` (``starts[0]``
    when None) by the exact metric, ``initial`` itself is the answer when it passes the checks.
    """
    t0 = time.perf_counter()
    if optimizer not in _OPTIMIZERS:
        raise InputError(f"optimizer must be one of {_OPTIMIZERS}, not {optimizer!r}")
    if not mask.any():
        raise InputError("the bone's region (mask) is empty")
    region = _Region(ctx.base_array, ctx.base, mask, max_points=200_000, seed=seed)
    polish_region = _Region(ctx.base_array, ctx.base, mask, max_points=50_000, seed=seed)
    self_msd = _self_similarity(ctx.base_array, mask)
    init = np.asarray(starts[0] if initial is None else initial, dtype=float)
    m0, n0, _ = _scores(region, ctx.pose_array, ctx.pose_index, init[None])
    opts = dict(center=center, sampling=sampling, seed=seed, optimizer=optimizer,
                iterations=iterations, threads=threads)
    total_it = 0
    # screening: the coarse levels from every start, ranked by the exact metric; with an
    # anatomical check, anatomically impossible results drop out (unless none is left)
    coarse = tuple(levels[:-1])
    candidates = []
    for start in starts:
        matrix = np.asarray(start, dtype=float)
        if len(starts) > 1 and coarse:
            matrix, it = _run_registration(ctx.base, ctx.pose, mask, initial=matrix,
                                           levels=coarse, **opts)
            total_it += it
        candidates.append(matrix)
    if extra_check is not None and len(candidates) > 1:
        candidates = [m for m in candidates if not extra_check(m)[0]] or candidates

    def distinct_best(mats: list[np.ndarray]) -> list[tuple[float, int, np.ndarray]]:
        ranked = sorted(((float(_scores(region, ctx.pose_array, ctx.pose_index, m[None])[0][0]), k, m)
                         for k, m in enumerate(mats)), key=lambda e: (e[0], e[1]))
        chosen: list[tuple[float, int, np.ndarray]] = []
        for entry in ranked:  # distinct solutions only: starts that met count once
            if len(chosen) >= keep:
                break
            if all(_max_shift(region.points, entry[2], f[2]) > 0.2 for f in chosen):
                chosen.append(entry)
        return chosen

    def judged(matrix: np.ndarray) -> tuple:
        """(metric, matrix, NCC, fraction inside, reason it fails or '', figures) of a result."""
        msd, ncc, frac = (float(v[0]) for v in _scores(region, ctx.pose_array, ctx.pose_index, matrix[None]))
        rose = msd > float(m0[0]) * (1 + 1e-6) + 1e-12 and _differs(region, ctx, matrix, init)
        reason = _check(msd, ncc, frac, self_msd, rose_from=float(m0[0]) if rose else None, min_ncc=min_ncc,
                        max_self_ratio=max_self_ratio)
        figures: dict[str, float] = {}
        if extra_check is not None:
            extra, figures = extra_check(matrix)
            reason = reason or extra
        return msd, matrix, ncc, frac, reason, figures

    def finish(entries: list[tuple[float, int, np.ndarray]], levels_here: tuple[int, ...]) -> list[tuple]:
        nonlocal total_it
        results = []
        for _, k, start in entries:
            matrix, it = _run_registration(ctx.base, ctx.pose, mask, initial=start,
                                           levels=levels_here, **opts)
            total_it += it
            if polish:
                matrix = _polish(polish_region, ctx, matrix, center)
            result = judged(matrix)
            log.debug("start %d: metric %.4g ncc %.3f %s", k, result[0], result[2], result[4] or "ok")
            results.append(result)
        return results

    screened = len(starts) > 1 and bool(coarse)
    done = finish(distinct_best(candidates), tuple(levels[-1:]) if screened else tuple(levels))
    if screened and extra_check is not None and all(d[4] for d in done):
        # every result fails: the smoothed coarse levels may have pulled a good start onto a
        # neighbour that looks alike, so the plausible starts go to the finest level directly
        plausible = [np.asarray(m, dtype=float) for m in starts if not extra_check(np.asarray(m, dtype=float))[0]]
        if plausible:
            done += finish(distinct_best(plausible), tuple(levels[-1:]))
    if all(d[4] and d[0] > float(m0[0]) for d in done):
        # every result fails and scores worse than the initial transform by the exact metric (the
        # smoothed levels can pull the optimiser off a start that was at the optimum): the
        # initial transform is then the answer, if it passes
        initial_result = judged(init)
        if not initial_result[4]:
            log.debug("every result scored worse than the initial transform (metric %.4g): kept", initial_result[0])
            done.append(initial_result)
    passing = [d for d in done if not d[4]] or done
    best = min(passing, key=lambda d: d[0])
    if twist is not None and len(passing) > 1:
        # metrics equal within their noise: the metric cannot tell (a nearly axisymmetric bone
        # leaves its twist loosely determined), so take the least twist relative to the parent
        ties = [d for d in passing if d is best or not _differs(region, ctx, d[1], best[1])]
        best = min(ties, key=lambda d: (abs(_twist_deg(twist[0], d[1], twist[1])), d[0]))
    msd, matrix, ncc, frac, reason, figures = best
    return BoneRegistration(matrix=matrix, metric=msd, initial_metric=float(m0[0]), ok=not reason,
                            reason=reason, iterations=total_it, ncc=ncc, initial_ncc=float(n0[0]),
                            seconds=time.perf_counter() - t0,
                            details={"self_similarity": self_msd, "inside": frac,
                                     "starts_tried": len(starts), **figures})


def register_bone(base: sitk.Image, pose: sitk.Image, mask: np.ndarray, *, initial: np.ndarray,
                  center: np.ndarray, levels: tuple[int, ...] = (4, 2, 1), sampling: float = 0.5,
                  seed: int = 20070101, optimizer: str = "lbfgs2", iterations: int = 200,
                  threads: int | None = None, min_ncc: float = 0.5,
                  max_self_ratio: float = 4.0) -> BoneRegistration:
    """Rigidly register one bone region of the base scan to a pose scan.

    Parameters
    ----------
    base, pose : SimpleITK.Image
        Fixed (base-pose) and moving (pose) scans, LPS mm; their grids may differ.
    mask : ndarray of bool, shape (Z, Y, X) of ``base``
        The bone's region in the base pose (the fixed-image mask; :func:`register_pose` passes the
        bone's label dilated by ``dilate_mm``).
    initial : ndarray of shape (4, 4)
        Starting base -> pose transform (rigid).
    center : ndarray of shape (3,)
        Centre of the VersorRigid3DTransform (the bone's centroid), LPS mm.
    levels : tuple of int
        Pyramid levels, coarse to fine: level ``l`` smooths with sigma ``l / 2`` voxels (0 at 1)
        and shrinks by ``l`` unless that would leave fewer than 300 voxels of the region.
    sampling : float
        Fraction of the region's voxels sampled by the metric (random, fixed ``seed``); 1 = all.
    seed : int
        Metric sampling seed.
    optimizer : {"lbfgs2", "gradient"}
        LBFGS2 quasi-Newton or regular-step gradient descent, both with scales from physical shift.
    iterations : int
        Maximum iterations per level.
    threads : int, optional
        Threads of each registration (pinned for reproducibility); default: SimpleITK's global
        default (``sitk.ProcessObject_SetGlobalDefaultNumberOfThreads``, which the workflow pins).
    min_ncc, max_self_ratio : float
        Quality-check limits (see the module docstring).

    Returns
    -------
    BoneRegistration
    """
    base_f = sitk.Cast(base, sitk.sitkFloat32)
    pose_f = sitk.Cast(pose, sitk.sitkFloat32)
    m = np.asarray(mask, dtype=bool)
    if m.shape != sitk.GetArrayViewFromImage(base).shape:
        raise InputError(f"bone mask shape {m.shape} does not match the base scan "
                         f"{sitk.GetArrayViewFromImage(base).shape}")
    ctx = _Context.make(base_f, pose_f)
    return _register(ctx, m, [np.asarray(initial, dtype=float)], center=np.asarray(center, float),
                     levels=tuple(levels), sampling=sampling, seed=seed, optimizer=optimizer,
                     iterations=iterations, threads=threads, min_ncc=min_ncc,
                     max_self_ratio=max_self_ratio)


# ----------------------------------------------------------------------------- initialisation
def _principal_axis(points: np.ndarray) -> np.ndarray:
    """Unit direction of largest spread of ``points`` (N, 3)."""
    return np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2][0]


def _perpendicular_axes(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit ``t`` to a right-handed orthonormal frame."""
    helper = np.eye(3)[int(np.argmin(np.abs(t)))]
    u = np.cross(t, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(t, u)


def _rotation_grid(axes: list[np.ndarray], max_deg: float, step_deg: float) -> np.ndarray:
    """Rotations R(a0, q0) @ R(a1, q1) @ ... over a grid of angles; shape (K, 3, 3)."""
    angles = np.deg2rad(np.arange(-max_deg, max_deg + 1e-9, step_deg))
    rots = [np.eye(3)]
    for axis in axes:
        per = [rotation_matrix(axis, q) for q in angles]
        rots = [r @ p for r in rots for p in per]
    return np.array(rots)


def _search_rotations(ctx: _Context, mask: np.ndarray, parent: np.ndarray, pivot: np.ndarray,
                      axes: list[np.ndarray], *, max_deg: float, step_deg: float, sigma_mm: float,
                      seed: int, top: int, core: np.ndarray | None = None,
                      forbidden: np.ndarray | None = None) -> list[np.ndarray]:
    """Best ``top`` transforms ``parent @ rotation about pivot`` on a grid, scored on smoothed scans.

    Rotations by more than ``max_deg`` in all are left out, and so are those that would push more
    than 5 % of the bone (``core``, base-pose voxels) into ``forbidden`` (the parent bone's
    base-pose label): bones do not interpenetrate.
    """
    sb, sp = ctx.smoothed(sigma_mm)
    region = _Region(sb, ctx.base, mask, max_points=1500, seed=seed)
    rots = _rotation_grid(axes, max_deg, step_deg)
    angle = np.degrees(np.arccos(np.clip((np.trace(rots, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    rots = rots[angle <= max_deg + 1e-6]
    if core is not None and forbidden is not None and forbidden.any():
        pts = _Region(ctx.base_array, ctx.base, core, max_points=1000, seed=seed).points
        moved = np.einsum("kij,nj->kni", rots, pts - pivot) + pivot
        idx = np.rint(apply_matrix(physical_to_index_matrix(ctx.base), moved)[..., ::-1]).astype(int)
        inside = np.all((idx >= 0) & (idx < np.array(forbidden.shape)), axis=-1)
        hit = np.zeros(inside.shape, dtype=bool)
        hit[inside] = forbidden[tuple(idx[inside].T)]
        keep = hit.mean(axis=1) <= 0.05
        rots = rots[keep] if keep.any() else rots
    mats = np.array([parent @ rigid_matrix(r, np.zeros(3), center=pivot) for r in rots])
    msd = np.empty(len(mats))
    for i in range(0, len(mats), 256):  # bounded memory
        m, _, frac = _scores(region, sp, ctx.pose_index, mats[i:i + 256])
        msd[i:i + 256] = np.where(frac >= 0.9, m, np.inf)
    order = np.argsort(msd, kind="stable")
    chosen: list[int] = []
    for i in order:
        if not np.isfinite(msd[i]) or len(chosen) >= top:
            break
        # keep candidates that differ by more than two grid steps
        if all(_angle_between(rots[i], rots[j]) > 2 * step_deg for j in chosen):
            chosen.append(int(i))
    return [mats[i] for i in chosen] or [parent.copy()]


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    c = np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def joint_pivot(labels: sitk.Image, parent_label: int, child_label: int) -> np.ndarray:
    """Prior centre of rotation between two bones, from the base-pose label map.

    The child's principal axis is followed from the child toward the parent; the pivot is the
    first point of that line, inside the parent, where the parent's depth (distance to its
    surface) reaches 90 % of the largest depth along the line: the centre of the parent's
    articular head for a condyle-like end.  If the line misses the parent, the pivot is the
    parent's deepest point within one child radius of the point of the parent nearest the child.

    Parameters
    ----------
    labels : SimpleITK.Image
        Base-pose label map.
    parent_label, child_label : int
        Label values.

    Returns
    -------
    ndarray of shape (3,)
        LPS mm.
    """
    from scipy.spatial import cKDTree

    lab = sitk.GetArrayViewFromImage(labels)
    par, chi = lab == parent_label, lab == child_label
    if not par.any() or not chi.any():
        raise InputError(f"label map: label {parent_label if not par.any() else child_label} has no voxel")
    spacing_zyx = np.asarray(labels.GetSpacing(), dtype=float)[::-1]
    pc, cc = voxel_points(labels, par), voxel_points(labels, chi)
    centroid = cc.mean(axis=0)
    _, sv, vt = np.linalg.svd(cc - centroid, full_matrices=False)
    axis = vt[0]
    d, i = cKDTree(pc).query(cc)
    near_c, near_p = cc[int(np.argmin(d))], pc[i[int(np.argmin(d))]]
    if axis @ (near_p - centroid) < 0:
        axis = -axis
    radius = max(2.0 * float(sv[1]) / np.sqrt(len(cc)), float(spacing_zyx.min()))
    box = _crop_box(par, int(np.ceil(3 * radius / spacing_zyx.min())) + 2)
    depth = ndimage.distance_transform_edt(par[box], sampling=spacing_zyx)
    origin_idx = np.array([box[2].start, box[1].start, box[0].start], dtype=float)
    to_index = physical_to_index_matrix(labels)
    half_len = float(np.max(np.abs((cc - centroid) @ axis)))
    reach = half_len + float(np.linalg.norm(near_p - near_c)) + 4.0 * radius
    steps = np.arange(0.0, reach, 0.25 * float(spacing_zyx.min()))
    line = centroid + steps[:, None] * axis
    idx = apply_matrix(to_index, line)[:, ::-1] - origin_idx[::-1]
    vals = ndimage.map_coordinates(depth, idx.T, order=1, mode="constant", cval=0.0)
    if vals.max() > 0.5 * float(spacing_zyx.min()):
        first = int(np.argmax(vals >= 0.9 * vals.max()))
        return line[first]
    # the axis misses the parent: deepest parent point near the contact point
    close = np.linalg.norm(pc - near_p, axis=1) <= 2.0 * radius
    zyx = np.rint(apply_matrix(to_index, pc[close])[:, ::-1] - origin_idx[::-1]).astype(int)
    return pc[close][int(np.argmax(depth[tuple(zyx.T)]))]


def _moments_start(base: sitk.Image, pose: sitk.Image) -> np.ndarray:
    """Translation between the intensity centres of mass of the two scans, as a 4x4 matrix."""
    tx = sitk.CenteredTransformInitializer(base, pose, sitk.VersorRigid3DTransform(),
                                           sitk.CenteredTransformInitializerFilter.MOMENTS)
    m = matrix_from_sitk(tx)
    m[:3, :3] = np.eye(3)
    return m


def check_anatomy(labels: sitk.Image, skeleton: Skeleton, transforms: Mapping[str, np.ndarray], *,
                  max_overlap: float = 0.1, max_dislocation: float = 1.0,
                  seed: int = 20070101) -> dict[str, str]:
    """The anatomical quality check of :func:`register_pose` on a given set of bone transforms.

    Bones are taken in topological order; a bone fails when its joint with its parent
    dislocates, or when it lies inside a bone taken before it that passed (see
    :func:`_anatomical_check`).

    Parameters
    ----------
    labels : SimpleITK.Image
        Bone label map of the base pose.
    skeleton : Skeleton
    transforms : mapping of str to ndarray of shape (4, 4)
        Bone -> base -> pose transform (every bone of the skeleton).
    max_overlap, max_dislocation : float
        Limits, as in :func:`register_pose`.
    seed : int
        Seed of the subsampling of each bone's voxels.

    Returns
    -------
    dict of str to str
        Bone -> ``""`` (passes) or the reason it fails.

    Raises
    ------
    InputError
        If a bone has no transform or no voxel in the label map.
    """
    lab = sitk.GetArrayFromImage(labels)
    for b in skeleton.bones:
        if b.name not in transforms:
            raise InputError(f"transforms: bone {b.name!r} has no transform")
        if not (lab == b.label).any():
            raise InputError(f"label map: bone {b.name!r} (label {b.label}) has no voxel")
    anatomy = _Anatomy(labels, lab, skeleton, seed=seed)
    out: dict[str, str] = {}
    for b in skeleton.topological():
        others = {n: np.asarray(transforms[n], dtype=float) for n, r in out.items() if not r}
        joint = None
        if b.parent is not None:
            others[b.parent] = np.asarray(transforms[b.parent], dtype=float)
            joint = anatomy.joint(labels, skeleton, b.name)
        out[b.name], _ = _anatomical_check(anatomy, b.name, np.asarray(transforms[b.name], dtype=float),
                                           others, joint, max_overlap=max_overlap,
                                           max_dislocation=max_dislocation)
    return out


# ----------------------------------------------------------------------------- a pose
class _Anatomy:
    """Base-pose bone geometry for the anatomical checks of :func:`register_pose`.

    ``depth`` holds, for every bone voxel, its distance (mm) to the nearest voxel outside its
    bone; ``points`` up to 4000 voxel centres per bone (fixed seed).
    """

    def __init__(self, base: sitk.Image, lab: np.ndarray, skeleton: Skeleton, *, seed: int) -> None:
        self.lab = lab
        self.to_index = physical_to_index_matrix(base)
        self.tolerance_mm = float(max(base.GetSpacing()))
        spacing_zyx = np.asarray(base.GetSpacing(), dtype=float)[::-1]
        self.depth = np.zeros(lab.shape, np.float32)
        self.points: dict[str, np.ndarray] = {}
        self.labels = {b.name: b.label for b in skeleton.bones}
        for b in skeleton.bones:
            core = lab == b.label
            box = _crop_box(core, 1)
            d = ndimage.distance_transform_edt(np.pad(core[box], 1), sampling=spacing_zyx)[1:-1, 1:-1, 1:-1]
            self.depth[box] = np.where(core[box], d, self.depth[box])
            self.points[b.name] = _Region(lab, base, core, max_points=4000, seed=seed).points

    def joint(self, labels: sitk.Image, skeleton: Skeleton, name: str) -> tuple[str, np.ndarray, float]:
        """``(parent, pivot, reach)`` of non-root bone ``name``: its parent, the prior joint centre
        (:func:`joint_pivot`) and the joint's scale: the larger of the distance from the pivot to
        the bone's nearest voxel and the bone's radius (twice the RMS spread of its voxels across
        its principal axis: the radius of a cylinder).  Sliding joints (a patella on its groove)
        move by a fraction of the bone's size; a bone registered onto a neighbour moves by more."""
        bone = skeleton.bone(name)
        pivot = joint_pivot(labels, skeleton.bone(bone.parent).label, bone.label)
        pts = self.points[name]
        sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        radius = 2.0 * float(sv[1]) / np.sqrt(len(pts))
        reach = float(np.min(np.linalg.norm(pts - pivot, axis=1)))
        return bone.parent, pivot, max(reach, radius)

    def overlap(self, name: str, matrix: np.ndarray,
                others: Mapping[str, np.ndarray]) -> tuple[float, str]:
        """Largest fraction of bone ``name``'s voxels, moved by ``matrix``, that lie more than a
        voxel deep inside another bone moved by its transform in ``others``; and that bone."""
        worst, which = 0.0, ""
        pts = self.points[name]
        shape = np.array(self.lab.shape)
        for other, m in others.items():
            if other == name:
                continue
            idx = np.rint(apply_matrix(self.to_index @ invert_rigid(m) @ matrix, pts)[:, ::-1]).astype(int)
            inside = np.all((idx >= 0) & (idx < shape), axis=1)
            hit = np.zeros(len(pts), dtype=bool)
            zyx = tuple(idx[inside].T)
            hit[inside] = (self.lab[zyx] == self.labels[other]) & (self.depth[zyx] > self.tolerance_mm)
            if hit.mean() > worst:
                worst, which = float(hit.mean()), other
        return worst, which


def _anatomical_check(anatomy: _Anatomy, name: str, matrix: np.ndarray,
                      others: Mapping[str, np.ndarray], joint: tuple[str, np.ndarray, float] | None,
                      *, max_overlap: float, max_dislocation: float) -> tuple[str, dict[str, float]]:
    """Reason (or ``""``) why bone ``name`` at ``matrix`` is anatomically impossible, and figures.

    ``joint = (parent, pivot, reach)``: the prior joint centre (base pose, LPS mm) and the
    joint's scale (``_Anatomy.joint``: the pivot's distance to the bone, at least the bone's
    radius).  A registration fails when the pivot moved with the bone and with its
    parent ends up more than ``max_dislocation * reach`` apart (the joint dislocates: the bone
    left its parent's articular head), or when more than ``max_overlap`` of the bone's voxels
    lie more than a voxel deep inside another registered bone (bones do not interpenetrate: the
    bone was registered onto a neighbour that looks alike).
    """
    figures: dict[str, float] = {}
    if joint is not None:
        parent, pivot, reach = joint
        gap = float(np.linalg.norm(apply_matrix(matrix, pivot) - apply_matrix(others[parent], pivot)))
        figures["dislocation_mm"] = gap
        figures["dislocation_limit_mm"] = float(max_dislocation * reach)
        if gap > max_dislocation * reach:
            return (f"the joint with {parent!r} dislocates by {gap:.1f} mm (limit "
                    f"{max_dislocation * reach:.1f} mm)"), figures
    frac, other = anatomy.overlap(name, matrix, others)
    figures["overlap"] = frac
    if frac > max_overlap:
        return (f"{100 * frac:.0f}% of the bone lies inside {other!r} (limit "
                f"{100 * max_overlap:.0f}%)"), figures
    return "", figures


def register_pose(base: sitk.Image, pose: sitk.Image, labels: sitk.Image, skeleton: Skeleton, *,
                  dilate_mm: float = 2.5, levels: tuple[int, ...] = (4, 2, 1),
                  sampling: float = 0.5, seed: int = 20070101, optimizer: str = "lbfgs2",
                  iterations: int = 200, threads: int | None = None, summaries: Mapping[str, dict] | None = None,
                  search_deg: float = 110.0, search_step_deg: float = 10.0,
                  search_sigma_mm: float = 1.5, search_top: int = 4, min_ncc: float = 0.5,
                  max_self_ratio: float = 4.0, exclusive: bool = True, max_overlap: float = 0.1,
                  max_dislocation: float = 1.0) -> dict[str, BoneRegistration]:
    """Register every bone of the base pose to one pose, initialised automatically.

    Parameters
    ----------
    base, pose : SimpleITK.Image
        Base-pose scan (fixed) and pose scan (moving).
    labels : SimpleITK.Image
        Bone label map of the base pose, on the base scan's grid (values = ``skeleton.labels``).
    skeleton : Skeleton
        Bone tree; bones are registered in topological order.
    dilate_mm : float
        Dilation of each bone's label giving its region (representative volume), mm.
    exclusive : bool
        Leave out of each bone's region the voxels nearer to another bone (:func:`nearest_bone`):
        the regions of neighbouring bones, which move differently, do not overlap, and a wide
        dilation does not pull a bone towards its neighbours.
    levels, sampling, seed, optimizer, iterations, threads
        See :func:`register_bone`.
    summaries : mapping, optional
        Accepted for compatibility and unused: the prior joint centres come from the label map
        (:func:`joint_pivot`), which locates the parent's articular head better than an OBB end
        (the palm has one head per finger).
    search_deg, search_step_deg : float
        Largest rotation and step of the grid search over rotations about each joint prior
        (degrees); rotations that push the bone into its parent are not tried.
    search_sigma_mm : float
        Gaussian smoothing of both scans for the grid search.
    search_top : int
        Number of distinct best grid rotations (more than two steps apart) tried as starts: each
        is registered over the coarse levels, the three best distinct results go on to the finest
        level and the polish, and the lowest final metric wins (ties within the metric's noise:
        the least twist relative to the parent).
    min_ncc, max_self_ratio : float
        Quality-check limits on intensities (see the module docstring).
    max_overlap, max_dislocation : float
        Anatomical quality-check limits (:func:`_anatomical_check`): the largest fraction of a
        bone's voxels allowed more than a voxel deep inside another bone that passed its check,
        and the largest separation of the joint prior moved with the bone and with its parent,
        in units of the prior's distance to the bone or the bone's radius, whichever is larger.  Both also choose among the final
        candidates of a bone.  Intensities alone cannot catch a bone registered onto a
        neighbour that looks alike (a finger's phalanx onto the next finger's).

    Returns
    -------
    dict of str to BoneRegistration
        One entry per bone of the skeleton, in topological order.  ``details`` holds
        ``dislocation_mm``, ``dislocation_limit_mm`` (non-root bones) and ``overlap``.

    Raises
    ------
    InputError
        If the label map does not share the base scan's grid or a bone's label is absent.
    """
    if not same_geometry(base, labels):
        raise InputError("label map: its grid (size/spacing/origin/direction) differs from the base scan")
    lab = sitk.GetArrayFromImage(labels)
    spacing = base.GetSpacing()
    masks: dict[str, np.ndarray] = {}
    owner = nearest_bone(lab, spacing, margin_mm=dilate_mm + 1e-6) if exclusive else None
    for b in skeleton.topological():
        core = lab == b.label
        if not core.any():
            raise InputError(f"label map: bone {b.name!r} (label {b.label}) has no voxel")
        masks[b.name] = dilate_mask(core, spacing, dilate_mm)
        if owner is not None:
            masks[b.name] &= owner == b.label
    centroids = {n: voxel_points(base, lab == skeleton.bone(n).label).mean(axis=0) for n in masks}

    ctx = _Context.make(sitk.Cast(base, sitk.sitkFloat32), sitk.Cast(pose, sitk.sitkFloat32))
    anatomy = _Anatomy(base, lab, skeleton, seed=seed)
    opts = dict(levels=tuple(levels), sampling=sampling, seed=seed, optimizer=optimizer,
                iterations=iterations, threads=threads, min_ncc=min_ncc,
                max_self_ratio=max_self_ratio)
    out: dict[str, BoneRegistration] = {}

    def checker(name: str, joint: tuple[str, np.ndarray, float] | None
                ) -> Callable[[np.ndarray], tuple[str, dict[str, float]]]:
        others = {n: r.matrix for n, r in out.items() if r.ok}
        if joint is not None:
            others[joint[0]] = out[joint[0]].matrix
        return lambda m: _anatomical_check(anatomy, name, m, others, joint, max_overlap=max_overlap,
                                           max_dislocation=max_dislocation)

    for b in skeleton.topological():
        t0, c0 = time.perf_counter(), time.process_time()
        name = b.name
        if b.parent is None:
            body = np.logical_or.reduce([masks[n] for n in masks])
            body_center = voxel_points(base, body).mean(axis=0)
            moments = _moments_start(ctx.base, ctx.pose)
            whole, _ = _run_registration(ctx.base, ctx.pose, body, initial=moments,
                                         center=body_center, levels=tuple(lv for lv in levels if lv > 1) or tuple(levels),
                                         sampling=min(sampling, 0.25), seed=seed,
                                         optimizer=optimizer, iterations=iterations,
                                         threads=threads)
            res = _register(ctx, masks[name], [whole, np.eye(4), moments],
                            center=centroids[name], initial=np.eye(4),
                            extra_check=checker(name, None), **opts)
        else:
            parent = out[b.parent].matrix
            joint = anatomy.joint(labels, skeleton, name)
            pivot = joint[1]
            check = checker(name, joint)
            t = centroids[name] - pivot
            t = t / np.linalg.norm(t) if np.linalg.norm(t) > 1e-9 else np.array([0.0, 0.0, 1.0])
            u, v = _perpendicular_axes(t)
            search = dict(max_deg=search_deg, step_deg=search_step_deg, sigma_mm=search_sigma_mm,
                          seed=seed, core=lab == b.label,
                          forbidden=lab == skeleton.bone(b.parent).label)
            starts = _search_rotations(ctx, masks[name], parent, pivot, [u, v], top=search_top, **search)
            twist = (parent, _principal_axis(voxel_points(base, lab == b.label)))
            res = _register(ctx, masks[name], starts, center=centroids[name], initial=parent,
                            twist=twist, extra_check=check, **opts)
            if not res.ok:  # large or twisted motion: search over all three axes, coarser
                log.info("bone %s: %s; widening the search to twist", name, res.reason)
                search["step_deg"] = 2 * search_step_deg
                wide = _search_rotations(ctx, masks[name], parent, pivot, [u, v, t], top=3,
                                         **search)
                res2 = _register(ctx, masks[name], wide, center=centroids[name], initial=parent,
                                 twist=twist, extra_check=check, **opts)
                if res2.ok or res2.metric < res.metric:
                    res = replace(res2, iterations=res.iterations + res2.iterations)
        res = replace(res, seconds=time.perf_counter() - t0,
                      details={**res.details, "cpu_seconds": time.process_time() - c0})
        out[name] = res
        log.info("bone %s: metric %.4g -> %.4g, NCC %.3f -> %.3f, %d it, %.2fs%s", name,
                 res.initial_metric, res.metric, res.initial_ncc, res.ncc, res.iterations,
                 res.seconds, "" if res.ok else f" FAILED: {res.reason}")
    return out


def registration_record(results: Mapping[str, BoneRegistration], *, base_pose: str,
                        pose: str) -> dict[str, Any]:
    """The JSON form of one pose's registrations.

    Returns
    -------
    dict
        ``{"space": "LPS-mm", "base_pose", "pose", "bones": {bone: {"matrix" (4x4 list),
        "metric", "initial_metric", "ok", "reason", "iterations", "ncc", "initial_ncc"}}}``.
    """
    return {
        "space": SPACE,
        "base_pose": base_pose,
        "pose": pose,
        "bones": {
            name: {
                "matrix": np.asarray(r.matrix, dtype=float).tolist(),
                "metric": float(r.metric),
                "initial_metric": float(r.initial_metric),
                "ok": bool(r.ok),
                "reason": r.reason,
                "iterations": int(r.iterations),
                "ncc": float(r.ncc),
                "initial_ncc": float(r.initial_ncc),
            }
            for name, r in results.items()
        },
    }
