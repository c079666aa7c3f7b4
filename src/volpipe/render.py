"""Direct volume rendering: ray marching in physical space with emission-absorption compositing.

Rays are cast in LPS millimetres from an orbit camera and converted to continuous voxel indices
through the image's direction, spacing and origin (:func:`volpipe.spatial.physical_to_index_matrix`),
so that an oblique, anisotropic grid renders the same anatomy as an identity grid.  Samples are
trilinear; colour and opacity come from a piecewise-linear transfer function over the intensity
normalised by a window (percentiles by default); opacity is corrected for the step length.
Compositing is front to back with early ray termination.  Empty space is skipped with a min-max
grid of 4-voxel blocks: a block is empty when the transfer function gives no opacity over its
intensity range, and a ray in an empty block leaps over the whole cube of empty blocks around it
(the chessboard distance to the nearest occupied block).  Shading is Blinn-Phong with a headlight
on the central-difference gradient, converted to physical space.  Maximum-intensity projection is
the second mode.  A clipping plane keeps one half-space; its cut face is lit with its normal.

One numba ``@njit(parallel=True)`` kernel casts the rays of both modes (shared ray setup and
output; one march per mode), over image rows in small dynamically scheduled chunks, without any
per-pixel allocation.  A ray keeps its current cell: while consecutive samples (shorter than a
voxel apart) stay in it, its 8 voxels, and the central-difference gradients at them once a
sample there is visible, are reused, and the empty-space grid is looked up only on entering a new
cell.  :func:`prepare_volume` does the per-volume work (block ranges, percentile sample)
once, for several views of one volume; VTK's ``vtkFixedPointVolumeRayCastMapper`` is available
as a reference (:func:`render_vtk`, optional dependency) for tests and benchmarks.

Camera convention
-----------------
At ``azimuth = elevation = 0`` the camera sits at ``focal_point + distance * base_direction``
(by default ``(0, -1, 0)``: anterior in LPS) and looks at the focal point with ``view_up``
(default ``(0, 0, 1)``: superior) pointing up in the image.  ``azimuth`` rotates the camera about
``view_up`` through the focal point, then ``elevation`` about the image's horizontal axis (a
positive elevation moves the camera up), as ``vtkCamera.Azimuth`` / ``Elevation``.  Image column 0
is on the left, row 0 at the top; the image's right is ``forward x up``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import SimpleITK as sitk
from numba import njit, prange

from volpipe.io import InputError, atomic_path
from volpipe.spatial import index_to_physical_matrix, physical_to_index_matrix, rotation_matrix

__all__ = [
    "Camera",
    "View",
    "TransferFunction",
    "TRANSFER_PRESETS",
    "transfer_function",
    "view_geometry",
    "project_points",
    "PreparedVolume",
    "prepare_volume",
    "render",
    "render_vtk",
    "write_png",
    "write_movie",
]

_LUT_SIZE = 1024
_SHIFT = 2  # empty-space blocks of 2**2 = 4 voxels
_ROW_CHUNK = 2  # image rows per dynamically scheduled parallel chunk
_SHADING = (0.2, 0.7, 0.25, 16.0)  # ambient, diffuse, specular, specular power


# ----------------------------------------------------------------------------- transfer functions
@dataclass(frozen=True)
class TransferFunction:
    """Piecewise-linear colour and opacity over normalised intensity.

    Parameters
    ----------
    name : str
        For error messages and captions.
    points : tuple of float, shape (N,)
        Normalised intensities in [0, 1], strictly increasing, N >= 2.
    colors : tuple of (r, g, b), shape (N, 3)
        Colour at each point, components in [0, 1].
    opacities : tuple of float, shape (N,)
        Opacity at each point for a path of ``unit_mm`` millimetres, in [0, 1].
    window : (float, float)
        Intensities mapped to 0 and 1: percentiles of the volume's voxels when ``window_mode`` is
        ``"percentile"``, absolute values (CT Hounsfield units, say) when ``"absolute"``.
    window_mode : {"percentile", "absolute"}
    unit_mm : float
        Path length the opacities are given for (``vtkVolumeProperty`` scalar opacity unit
        distance).
    """

    name: str
    points: tuple[float, ...]
    colors: tuple[tuple[float, float, float], ...]
    opacities: tuple[float, ...]
    window: tuple[float, float] = (1.0, 99.5)
    window_mode: str = "percentile"
    unit_mm: float = 1.0

    def __post_init__(self) -> None:
        where = f"transfer function {self.name!r}"
        pts = np.asarray(self.points, dtype=float)
        cols = np.asarray(self.colors, dtype=float)
        ops = np.asarray(self.opacities, dtype=float)
        if pts.ndim != 1 or len(pts) < 2:
            raise InputError(f"{where}: needs at least 2 points, got {len(np.atleast_1d(pts))}")
        if cols.shape != (len(pts), 3) or ops.shape != (len(pts),):
            raise InputError(
                f"{where}: {len(pts)} points need {len(pts)} colours (r, g, b) and "
                f"{len(pts)} opacities, got shapes {cols.shape} and {ops.shape}"
            )
        if not (np.all(np.isfinite(pts)) and np.all(np.diff(pts) > 0)):
            raise InputError(f"{where}: points must be finite and strictly increasing: {self.points}")
        if pts[0] < 0 or pts[-1] > 1:
            raise InputError(f"{where}: points must lie in [0, 1] (normalised intensity)")
        for label, arr in (("colours", cols), ("opacities", ops)):
            if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
                raise InputError(f"{where}: {label} must lie in [0, 1]")
        if self.window_mode not in ("percentile", "absolute"):
            raise InputError(
                f"{where}: window_mode must be 'percentile' or 'absolute', not {self.window_mode!r}"
            )
        lo, hi = (float(v) for v in self.window)
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise InputError(f"{where}: window {self.window} must be two finite increasing values")
        if self.window_mode == "percentile" and (lo < 0 or hi > 100):
            raise InputError(f"{where}: percentile window {self.window} must lie in [0, 100]")
        if not (self.unit_mm > 0):
            raise InputError(f"{where}: unit_mm must be positive, not {self.unit_mm}")

    def table(self, n: int = _LUT_SIZE) -> np.ndarray:
        """Colour and opacity sampled at ``n`` evenly spaced normalised intensities.

        Returns
        -------
        ndarray of shape (n, 4), float32
            RGB and opacity (per ``unit_mm``), row k at intensity ``k / (n - 1)``.
        """
        s = np.linspace(0.0, 1.0, n)
        pts = np.asarray(self.points, dtype=float)
        cols = np.asarray(self.colors, dtype=float)
        out = np.empty((n, 4), dtype=np.float32)
        for c in range(3):
            out[:, c] = np.interp(s, pts, cols[:, c])
        out[:, 3] = np.interp(s, pts, np.asarray(self.opacities, dtype=float))
        return out

    def intensity_window(self, values: np.ndarray) -> tuple[float, float]:
        """The intensities ``(lo, hi)`` mapped to 0 and 1 for the voxels ``values``."""
        if self.window_mode == "absolute":
            return float(self.window[0]), float(self.window[1])
        lo, hi = np.percentile(_subsample(values), self.window)
        lo, hi = float(lo), float(hi)
        if hi <= lo:  # a constant volume: any window works, keep it non-degenerate
            hi = lo + 1.0
        return lo, hi


def _subsample(values: np.ndarray, limit: int = 1 << 18) -> np.ndarray:
    """A regular (deterministic) subsample of at most about ``limit`` voxels, for percentiles."""
    flat = np.asarray(values).reshape(-1)
    stride = max(1, flat.size // limit) | 1  # odd: no aliasing with even grid sizes
    return flat[::stride]


def _tf(name: str, points, colors, opacities, **kw) -> TransferFunction:
    return TransferFunction(
        name, tuple(points), tuple(tuple(c) for c in colors), tuple(opacities), **kw
    )


_SKIN = (0.93, 0.75, 0.62)
_FLESH = (0.80, 0.35, 0.28)
_IVORY = (0.96, 0.93, 0.82)

TRANSFER_PRESETS: dict[str, TransferFunction] = {
    # Skin surface: everything above the noise floor is opaque skin-coloured tissue.
    "mri-skin": _tf(
        "mri-skin",
        (0.0, 0.12, 0.25, 1.0),
        (_SKIN, _SKIN, _SKIN, (1.0, 0.9, 0.8)),
        (0.0, 0.0, 0.9, 0.95),
    ),
    # Translucent soft tissue, denser (and redder) with intensity.
    "mri-soft-tissue": _tf(
        "mri-soft-tissue",
        (0.0, 0.12, 0.3, 0.6, 1.0),
        ((0.0, 0.0, 0.0), _FLESH, (0.9, 0.5, 0.35), (1.0, 0.8, 0.6), (1.0, 0.95, 0.85)),
        (0.0, 0.0, 0.04, 0.15, 0.4),
    ),
    # The brightest structures (fatty marrow in T1 MRI, the phantom's bone) opaque and ivory.
    "mri-bone": _tf(
        "mri-bone",
        (0.0, 0.55, 0.75, 1.0),
        (_IVORY, _IVORY, _IVORY, (1.0, 1.0, 1.0)),
        (0.0, 0.0, 0.85, 0.95),
    ),
    # CT in Hounsfield units.
    "ct-bone": _tf(
        "ct-bone",
        (0.0, 0.4, 0.5, 1.0),
        (_IVORY, _IVORY, _IVORY, (1.0, 1.0, 1.0)),
        (0.0, 0.0, 0.85, 0.95),
        window=(-1000.0, 2000.0),
        window_mode="absolute",
    ),
    "ct-soft": _tf(
        "ct-soft",
        (0.0, 0.3, 0.45, 0.55, 0.65, 1.0),
        ((0, 0, 0), _SKIN, _FLESH, (0.9, 0.5, 0.4), _IVORY, (1.0, 1.0, 1.0)),
        (0.0, 0.0, 0.05, 0.1, 0.8, 0.9),
        window=(-1000.0, 1000.0),
        window_mode="absolute",
    ),
}


def transfer_function(preset: str) -> TransferFunction:
    """The transfer-function preset called ``preset``.

    Parameters
    ----------
    preset : str
        One of ``TRANSFER_PRESETS``: "mri-skin", "mri-soft-tissue", "mri-bone", "ct-bone",
        "ct-soft".

    Raises
    ------
    InputError
        For an unknown name (the message lists the known ones).
    """
    try:
        return TRANSFER_PRESETS[preset]
    except (KeyError, TypeError):
        known = ", ".join(TRANSFER_PRESETS)
        raise InputError(f"unknown transfer function {preset!r} (presets: {known})") from None


# ----------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Camera:
    """An orbit camera around a focal point (LPS mm; see the module docstring for conventions).

    Parameters
    ----------
    azimuth, elevation : float
        Orbit angles in degrees.
    distance : float or None
        Camera to focal point distance in mm; ``None``: far enough to see the whole volume.
    focal_point : (x, y, z) or None
        Point looked at, LPS mm; ``None``: the volume's centre.
    view_up : (x, y, z)
        Direction that points up in the image at zero elevation.
    projection : {"orthographic", "perspective"}
    fov_deg : float
        Vertical field of view of the perspective camera, degrees.
    parallel_scale : float or None
        Half the image height in mm for the orthographic camera; ``None``: the volume's bounding
        sphere radius (the whole volume fits).
    base_direction : (x, y, z)
        Direction from the focal point to the camera at zero azimuth and elevation.
    zoom : float
        Magnification: divides the orthographic half height and the perspective tan(fov / 2).
    """

    azimuth: float = 0.0
    elevation: float = 0.0
    distance: float | None = None
    focal_point: tuple[float, float, float] | None = None
    view_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    projection: str = "orthographic"
    fov_deg: float = 30.0
    parallel_scale: float | None = None
    base_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    zoom: float = 1.0

    def __post_init__(self) -> None:
        if not (self.zoom > 0 and math.isfinite(self.zoom)):
            raise InputError(f"camera: zoom must be a positive number, not {self.zoom}")
        if self.projection not in ("orthographic", "perspective"):
            raise InputError(
                f"camera: projection must be 'orthographic' or 'perspective', not {self.projection!r}"
            )
        if not (0.0 < self.fov_deg < 180.0):
            raise InputError(f"camera: fov_deg must lie in (0, 180), not {self.fov_deg}")
        if self.distance is not None and not (self.distance > 0):
            raise InputError(f"camera: distance must be positive, not {self.distance}")
        if self.parallel_scale is not None and not (self.parallel_scale > 0):
            raise InputError(f"camera: parallel_scale must be positive, not {self.parallel_scale}")
        up = np.asarray(self.view_up, dtype=float)
        base = np.asarray(self.base_direction, dtype=float)
        if up.shape != (3,) or base.shape != (3,) or np.linalg.norm(up) == 0:
            raise InputError("camera: view_up and base_direction must be non-zero 3-vectors")
        if np.linalg.norm(np.cross(up, base)) < 1e-6 * np.linalg.norm(up) * np.linalg.norm(base):
            raise InputError("camera: view_up must not be parallel to base_direction")


@dataclass(frozen=True)
class View:
    """A camera resolved against a volume: where it is and how pixels map to rays (LPS mm).

    Attributes
    ----------
    eye : ndarray of shape (3,)
        Camera position.
    forward, right, up : ndarray of shape (3,)
        Orthonormal viewing direction, image-right and image-up directions.
    orthographic : bool
    half_height : float
        Orthographic: half the image height in mm.  Perspective: tan(fov / 2).
    """

    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    orthographic: bool
    half_height: float


def _bounds(image: sitk.Image) -> tuple[np.ndarray, float]:
    """Centre (LPS mm) and bounding-sphere radius of the image's voxel centres, plus half a voxel."""
    m = index_to_physical_matrix(image)
    n = np.array(image.GetSize(), dtype=float) - 1.0
    corners = np.array([[a, b, c] for a in (0, n[0]) for b in (0, n[1]) for c in (0, n[2])])
    phys = corners @ m[:3, :3].T + m[:3, 3]
    centre = (n / 2.0) @ m[:3, :3].T + m[:3, 3]
    radius = float(np.max(np.linalg.norm(phys - centre, axis=1)))
    return centre, radius + 0.5 * float(np.linalg.norm(image.GetSpacing()))


def view_geometry(camera: Camera, image: sitk.Image) -> View:
    """Resolve ``camera`` against the volume ``image`` (default focal point, distance, scale)."""
    centre, radius = _bounds(image)
    focal = centre if camera.focal_point is None else np.asarray(camera.focal_point, dtype=float)
    up = np.asarray(camera.view_up, dtype=float)
    up = up / np.linalg.norm(up)
    back = np.asarray(camera.base_direction, dtype=float)
    back = back - up * (back @ up)  # orthogonalise against view up
    back = back / np.linalg.norm(back)
    back = rotation_matrix(up, math.radians(camera.azimuth)) @ back
    horizontal = np.cross(back, up)  # vtkCamera.Elevation's axis
    tilt = rotation_matrix(horizontal, math.radians(camera.elevation))
    back, up = tilt @ back, tilt @ up
    forward = -back
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    gap = float(np.linalg.norm(focal - centre)) + radius
    if camera.projection == "orthographic":
        half = camera.parallel_scale if camera.parallel_scale is not None else radius
        distance = camera.distance if camera.distance is not None else 2.0 * gap + 1.0
    else:
        half = math.tan(math.radians(camera.fov_deg) / 2.0)
        distance = (
            camera.distance
            if camera.distance is not None
            else gap / math.sin(math.radians(camera.fov_deg) / 2.0)
        )
    return View(
        eye=focal + back * distance,
        forward=forward,
        right=right,
        up=up,
        orthographic=camera.projection == "orthographic",
        half_height=float(half) / camera.zoom,
    )


def project_points(
    view: View, points: np.ndarray, *, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of physical points in an image rendered with ``view``.

    Parameters
    ----------
    view : View
        From :func:`view_geometry`.
    points : ndarray of shape (N, 3)
        LPS mm.
    size : (height, width)
        Image size, as given to :func:`render`.

    Returns
    -------
    pixels : ndarray of shape (N, 2)
        ``(column, row)`` continuous pixel coordinates; the centre of pixel ``[r, c]`` is at
        ``(c, r)`` (matplotlib's ``imshow`` convention).
    depth : ndarray of shape (N,)
        Distance along the viewing direction from the camera, mm (negative: behind).
    """
    h, w = size
    rel = np.asarray(points, dtype=float) - view.eye
    depth = rel @ view.forward
    xr, yr = rel @ view.right, rel @ view.up
    if view.orthographic:
        xn, yn = xr / view.half_height, yr / view.half_height
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            xn, yn = xr / (depth * view.half_height), yr / (depth * view.half_height)
    aspect = w / h
    col = (xn / aspect + 1.0) * w / 2.0 - 0.5
    row = (1.0 - yn) * h / 2.0 - 0.5
    return np.stack([col, row], axis=-1), depth


# ----------------------------------------------------------------------------- numba kernels
@njit(cache=True, inline="always")
def _cell(n, x):
    """Lower and upper voxel index and fraction of continuous index ``x`` on an axis of ``n``."""
    x = min(max(x, 0.0), n - 1.0)
    i0 = min(int(x), n - 2) if n > 1 else 0
    return i0, min(i0 + 1, n - 1), x - i0


@njit(cache=True, inline="always")
def _lerp3(fx, fy, fz, c000, c001, c010, c011, c100, c101, c110, c111):
    """Trilinear interpolation of corner values ``c[z][y][x]`` at fractions (fx, fy, fz)."""
    c00 = c000 + fx * (c001 - c000)
    c01 = c010 + fx * (c011 - c010)
    c10 = c100 + fx * (c101 - c100)
    c11 = c110 + fx * (c111 - c110)
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    return c0 + fz * (c1 - c0)


@njit(cache=True, inline="always")
def _corners(vol, k0, k1, j0, j1, i0, i1):
    """The 8 voxels of a cell, in the ``c[z][y][x]`` order of :func:`_lerp3c`."""
    return (vol[k0, j0, i0], vol[k0, j0, i1], vol[k0, j1, i0], vol[k0, j1, i1],
            vol[k1, j0, i0], vol[k1, j0, i1], vol[k1, j1, i0], vol[k1, j1, i1])


@njit(cache=True, inline="always")
def _lerp3c(fx, fy, fz, c):
    """Trilinear interpolation of a cell's 8 values ``c`` (from :func:`_corners`)."""
    return _lerp3(fx, fy, fz, c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7])


@njit(cache=True, inline="always")
def _corner_gradients(vol, c, i0, j0, k0):
    """Central differences (not halved; clamped at the border) at a cell's 8 voxels ``c``.

    Interpolated trilinearly they give ``T(q + e_k) - T(q - e_k)`` of the trilinear interpolant
    ``T`` (the difference is linear in the voxels), from the cell's 8 voxels and the 24 beyond
    its faces, read once per cell instead of once per sample.

    Returns
    -------
    gx, gy, gz : tuples of 8 values, in the order of :func:`_corners`
    """
    nz, ny, nx = vol.shape
    i1, j1, k1 = min(i0 + 1, nx - 1), min(j0 + 1, ny - 1), min(k0 + 1, nz - 1)
    im, ip = max(i0 - 1, 0), min(i0 + 2, nx - 1)
    jm, jp = max(j0 - 1, 0), min(j0 + 2, ny - 1)
    km, kp = max(k0 - 1, 0), min(k0 + 2, nz - 1)
    gx = (c[1] - vol[k0, j0, im], vol[k0, j0, ip] - c[0],
          c[3] - vol[k0, j1, im], vol[k0, j1, ip] - c[2],
          c[5] - vol[k1, j0, im], vol[k1, j0, ip] - c[4],
          c[7] - vol[k1, j1, im], vol[k1, j1, ip] - c[6])
    gy = (c[2] - vol[k0, jm, i0], c[3] - vol[k0, jm, i1],
          vol[k0, jp, i0] - c[0], vol[k0, jp, i1] - c[1],
          c[6] - vol[k1, jm, i0], c[7] - vol[k1, jm, i1],
          vol[k1, jp, i0] - c[4], vol[k1, jp, i1] - c[5])
    gz = (c[4] - vol[km, j0, i0], c[5] - vol[km, j0, i1],
          c[6] - vol[km, j1, i0], c[7] - vol[km, j1, i1],
          vol[kp, j0, i0] - c[0], vol[kp, j0, i1] - c[1],
          vol[kp, j1, i0] - c[2], vol[kp, j1, i1] - c[3])
    return gx, gy, gz


@njit(cache=True, inline="always")
def _power(x, p):
    """``x ** p`` for ``x`` in [0, 1]; by repeated squaring when ``p`` is a small integer."""
    n = int(p)
    if n != p or n < 0 or n > 64:
        return x**p
    result = 1.0
    while n > 0:
        if n & 1:
            result *= x
        x *= x
        n >>= 1
    return result


@njit(cache=True, inline="always")
def _pixel_ray(i, j, h, w, cam, ortho, half):
    """Origin and unit direction (physical) of the ray through pixel (row i, column j)."""
    aspect = w / h
    xn = ((j + 0.5) / w * 2.0 - 1.0) * aspect
    yn = 1.0 - (i + 0.5) / h * 2.0
    if ortho:
        ox = cam[0, 0] + half * (xn * cam[2, 0] + yn * cam[3, 0])
        oy = cam[0, 1] + half * (xn * cam[2, 1] + yn * cam[3, 1])
        oz = cam[0, 2] + half * (xn * cam[2, 2] + yn * cam[3, 2])
        return ox, oy, oz, cam[1, 0], cam[1, 1], cam[1, 2]
    dx = cam[1, 0] + half * (xn * cam[2, 0] + yn * cam[3, 0])
    dy = cam[1, 1] + half * (xn * cam[2, 1] + yn * cam[3, 1])
    dz = cam[1, 2] + half * (xn * cam[2, 2] + yn * cam[3, 2])
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    return cam[0, 0], cam[0, 1], cam[0, 2], dx / norm, dy / norm, dz / norm


@njit(cache=True, inline="always")
def _slab(t0, t1, q, d, hi):
    """Clip the interval [t0, t1] of q + t d to 0 <= coordinate <= hi."""
    if abs(d) < 1e-12:
        if q < -1e-6 or q > hi + 1e-6:
            return 1.0, 0.0
        return t0, t1
    ta = (0.0 - q) / d
    tb = (hi - q) / d
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@njit(cache=True, inline="always")
def _ray_setup(i, j, h, w, cam, ortho, half, mat, clip, shape):
    """Index-space origin and direction of a pixel's ray, its interval inside the volume, and
    where it enters through the clipping plane (``tc``; -1e30 when it does not)."""
    ox, oy, oz, dx, dy, dz = _pixel_ray(i, j, h, w, cam, ortho, half)
    qx = mat[0, 0] * ox + mat[0, 1] * oy + mat[0, 2] * oz + mat[0, 3]
    qy = mat[1, 0] * ox + mat[1, 1] * oy + mat[1, 2] * oz + mat[1, 3]
    qz = mat[2, 0] * ox + mat[2, 1] * oy + mat[2, 2] * oz + mat[2, 3]
    ex = mat[0, 0] * dx + mat[0, 1] * dy + mat[0, 2] * dz
    ey = mat[1, 0] * dx + mat[1, 1] * dy + mat[1, 2] * dz
    ez = mat[2, 0] * dx + mat[2, 1] * dy + mat[2, 2] * dz
    t0, t1, tc = 0.0, 1e30, -1e30
    t0, t1 = _slab(t0, t1, qx, ex, shape[2] - 1.0)
    t0, t1 = _slab(t0, t1, qy, ey, shape[1] - 1.0)
    t0, t1 = _slab(t0, t1, qz, ez, shape[0] - 1.0)
    if clip[2, 0] > 0.5:  # keep n . (p - p0) >= 0
        s0 = (
            clip[1, 0] * (ox - clip[0, 0])
            + clip[1, 1] * (oy - clip[0, 1])
            + clip[1, 2] * (oz - clip[0, 2])
        )
        sd = clip[1, 0] * dx + clip[1, 1] * dy + clip[1, 2] * dz
        if abs(sd) < 1e-12:
            if s0 < 0.0:
                t1 = -1.0
        elif sd > 0.0:
            if -s0 / sd >= t0:
                t0 = -s0 / sd
                tc = t0
        else:
            t1 = min(t1, -s0 / sd)
    return qx, qy, qz, ex, ey, ez, dx, dy, dz, t0, t1, tc


@njit(cache=True, inline="always")
def _empty_exit(q, e, b, reach, shift):
    """Ray parameter increment to leave blocks ``b - reach + 1 .. b + reach - 1`` on one axis."""
    if e > 1e-12:
        return (((b + reach) << shift) - q) / e
    if e < -1e-12:
        return (((b - reach + 1) << shift) - q) / e
    return 1e30


@njit(cache=True, inline="always")
def _block_exit(q, e, b, shift):
    """Ray parameter increment to leave block ``b`` (of ``2**shift`` voxels) along one axis."""
    if e > 1e-12:
        return (((b + 1) << shift) - q) / e
    if e < -1e-12:
        return ((b << shift) - q) / e
    return 1e30


@njit(cache=True, fastmath=True)
def _composite_ray(vol, lo, scale, skip, shift, lut, gmat, clip, step, shading, termination,
                   qx, qy, qz, ex, ey, ez, dx, dy, dz, t0, t1, tc):
    """Front-to-back emission-absorption along one ray: premultiplied (r, g, b, alpha).

    The ray's cell (its 8 voxels, and their gradients once a sample in it is visible) is kept
    while consecutive samples stay in it, as the step is shorter than a voxel; the empty-space
    grid is read on entering a cell (a cell lies in one block's range).
    """
    nz, ny, nx = vol.shape
    nbz, nby, nbx = skip.shape
    nl = lut.shape[0] - 1
    ka, kd, ks, power = shading[0], shading[1], shading[2], shading[3]
    shade = shading[4] > 0.5
    cap = 1.5 * step  # samples this close behind the clipping plane belong to the cut face
    cr = 0.0
    cg = 0.0
    cb = 0.0
    acc = 0.0
    ci, cj, ck = -2, -2, -2  # no cell yet: fractions out of [0, 1]
    c = _corners(vol, 0, 0, 0, 0, 0, 0)
    gx, gy, gz = c, c, c  # the current cell's gradients, valid while ``fresh``
    fresh = False
    t = math.ceil(t0 / step) * step
    while t <= t1:
        x = qx + t * ex
        y = qy + t * ey
        z = qz + t * ez
        fx = x - ci
        fy = y - cj
        fz = z - ck
        if not (0.0 <= fx <= 1.0 and 0.0 <= fy <= 1.0 and 0.0 <= fz <= 1.0):
            # a new cell: is its block empty? (a cell never spans two blocks' ranges)
            bx = min(max(int(x) >> shift, 0), nbx - 1)
            by = min(max(int(y) >> shift, 0), nby - 1)
            bz = min(max(int(z) >> shift, 0), nbz - 1)
            reach = skip[bz, by, bx]
            if reach > 0:
                # every block within ``reach - 1`` blocks (chessboard) is empty too
                dt = min(
                    _empty_exit(x, ex, bx, reach, shift),
                    min(_empty_exit(y, ey, by, reach, shift),
                        _empty_exit(z, ez, bz, reach, shift)),
                )
                t_next = math.ceil((t + dt) / step) * step
                t = t_next if t_next > t else t + step
                continue
            i0, i1, fx = _cell(nx, x)
            j0, j1, fy = _cell(ny, y)
            k0, k1, fz = _cell(nz, z)
            c = _corners(vol, k0, k1, j0, j1, i0, i1)
            ci, cj, ck = i0, j0, k0
            fresh = False
        v = min(max((_lerp3c(fx, fy, fz, c) - lo) * scale, 0.0), 1.0)
        li = int(v * nl + 0.5)
        a = lut[li, 3]
        if a > 0.0:
            sr = lut[li, 0]
            sg = lut[li, 1]
            sb = lut[li, 2]
            if shade:
                if t - tc < cap:  # on the cut face: lit as the clipping plane
                    px, py, pz = clip[1, 0], clip[1, 1], clip[1, 2]
                else:
                    if not fresh:
                        gx, gy, gz = _corner_gradients(vol, c, ci, cj, ck)
                        fresh = True
                    ux = _lerp3c(fx, fy, fz, gx)
                    uy = _lerp3c(fx, fy, fz, gy)
                    uz = _lerp3c(fx, fy, fz, gz)
                    px = gmat[0, 0] * ux + gmat[0, 1] * uy + gmat[0, 2] * uz
                    py = gmat[1, 0] * ux + gmat[1, 1] * uy + gmat[1, 2] * uz
                    pz = gmat[2, 0] * ux + gmat[2, 1] * uy + gmat[2, 2] * uz
                mag = math.sqrt(px * px + py * py + pz * pz)
                if mag > 1e-6:
                    # headlight: light and half vector along the ray, two-sided
                    ndl = abs(px * dx + py * dy + pz * dz) / mag
                    diffuse = ka + kd * ndl
                    spec = ks * _power(ndl, power)
                    sr = min(sr * diffuse + spec, 1.0)
                    sg = min(sg * diffuse + spec, 1.0)
                    sb = min(sb * diffuse + spec, 1.0)
                else:
                    sr *= ka + kd
                    sg *= ka + kd
                    sb *= ka + kd
            wgt = (1.0 - acc) * a
            cr += wgt * sr
            cg += wgt * sg
            cb += wgt * sb
            acc += wgt
            if acc >= termination:
                break
        t += step
    return cr, cg, cb, acc


@njit(cache=True, fastmath=True)
def _mip_ray(vol, lo, scale, block_max, shift, step, qx, qy, qz, ex, ey, ez, t0, t1):
    """Windowed maximum intensity along one ray: (grey, grey, grey, 1), or zeros for a miss.

    Blocks whose maximum does not exceed the maximum so far are leapt over.  (Stopping once the
    maximum reaches the window's top was measured: about 5 % slower on the benchmark volume,
    where few rays get there.)
    """
    nz, ny, nx = vol.shape
    nbz, nby, nbx = block_max.shape
    best = -1e38
    hit = False
    t = math.ceil(t0 / step) * step
    while t <= t1:
        x = qx + t * ex
        y = qy + t * ey
        z = qz + t * ez
        hit = True
        bx = min(max(int(x) >> shift, 0), nbx - 1)
        by = min(max(int(y) >> shift, 0), nby - 1)
        bz = min(max(int(z) >> shift, 0), nbz - 1)
        if block_max[bz, by, bx] <= best:
            dt = min(
                _block_exit(x, ex, bx, shift),
                min(_block_exit(y, ey, by, shift), _block_exit(z, ez, bz, shift)),
            )
            t_next = math.ceil((t + dt) / step) * step
            t = t_next if t_next > t else t + step
            continue
        i0, i1, fx = _cell(nx, x)
        j0, j1, fy = _cell(ny, y)
        k0, k1, fz = _cell(nz, z)
        v = _lerp3c(fx, fy, fz, _corners(vol, k0, k1, j0, j1, i0, i1))
        if v > best:
            best = v
        t += step
    if not hit:
        return 0.0, 0.0, 0.0, 0.0
    g = min(max((best - lo) * scale, 0.0), 1.0)
    return g, g, g, 1.0


@njit(parallel=True, cache=True, fastmath=True)
def _render_kernel(
    vol, lo, scale, skip, block_max, shift, lut, mat, gmat, cam, ortho, half, clip, step,
    shading, termination, mip, out,
):
    """Cast one ray per pixel of ``out`` (H, W, 4): composite, or MIP when ``mip``.

    Rows are parallel; the caller picks the scheduling (``numba.set_parallel_chunksize``).
    """
    h, w = out.shape[0], out.shape[1]
    shape = vol.shape
    for i in prange(h):
        for j in range(w):
            qx, qy, qz, ex, ey, ez, dx, dy, dz, t0, t1, tc = _ray_setup(
                i, j, h, w, cam, ortho, half, mat, clip, shape
            )
            r = g = b = a = 0.0
            if t0 <= t1:
                if mip:
                    r, g, b, a = _mip_ray(vol, lo, scale, block_max, shift, step,
                                          qx, qy, qz, ex, ey, ez, t0, t1)
                else:
                    r, g, b, a = _composite_ray(vol, lo, scale, skip, shift, lut, gmat, clip,
                                                step, shading, termination,
                                                qx, qy, qz, ex, ey, ez, dx, dy, dz, t0, t1, tc)
            out[i, j, 0] = r
            out[i, j, 1] = g
            out[i, j, 2] = b
            out[i, j, 3] = a


@njit(parallel=True, cache=True, fastmath=True)
def _block_min_max(vol, block, out_min, out_max):
    """Min and max of each block of ``block``^3 voxels, extended by one voxel on the high side
    (the voxels a trilinear sample inside the block reads).

    Separable, per slab of ``block + 1`` planes: reduce over z into one plane (contiguous rows),
    then over y, then over x; each slab's buffers stay in cache.
    """
    nz, ny, nx = vol.shape
    nbz, nby, nbx = out_min.shape
    for bz in prange(nbz):
        k0 = bz * block
        k1 = min(k0 + block + 1, nz)
        pmin = vol[k0].copy()  # one (Y, X) plane per slab, not per voxel
        pmax = vol[k0].copy()
        for k in range(k0 + 1, k1):
            for j in range(ny):
                for i in range(nx):
                    v = vol[k, j, i]
                    pmin[j, i] = min(pmin[j, i], v)
                    pmax[j, i] = max(pmax[j, i], v)
        for by in range(nby):
            j0 = by * block
            j1 = min(j0 + block + 1, ny)
            for j in range(j0 + 1, j1):
                for i in range(nx):
                    pmin[j0, i] = min(pmin[j0, i], pmin[j, i])
                    pmax[j0, i] = max(pmax[j0, i], pmax[j, i])
            for bx in range(nbx):
                i0 = bx * block
                lo = pmin[j0, i0]
                hi = pmax[j0, i0]
                for i in range(i0 + 1, min(i0 + block + 1, nx)):
                    lo = min(lo, pmin[j0, i])
                    hi = max(hi, pmax[j0, i])
                out_min[bz, by, bx] = lo
                out_max[bz, by, bx] = hi


@njit(cache=True)
def _chessboard_reach(occupied, cap):
    """Chessboard distance (in blocks, at most ``cap``) from each block to an occupied one."""
    nz, ny, nx = occupied.shape
    d = np.empty((nz, ny, nx), dtype=np.int32)
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                d[k, j, i] = 0 if occupied[k, j, i] else cap
    # two raster passes over the 26-neighbourhood are exact for the chessboard metric
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                best = d[k, j, i]
                for dk in range(-1, 1):
                    for dj in range(-1, 2):
                        for di in range(-1, 2):
                            if dk == 0 and (dj > 0 or (dj == 0 and di >= 0)):
                                continue
                            kk, jj, ii = k + dk, j + dj, i + di
                            if 0 <= kk < nz and 0 <= jj < ny and 0 <= ii < nx:
                                best = min(best, d[kk, jj, ii] + 1)
                d[k, j, i] = best
    for k in range(nz - 1, -1, -1):
        for j in range(ny - 1, -1, -1):
            for i in range(nx - 1, -1, -1):
                best = d[k, j, i]
                for dk in range(0, 2):
                    for dj in range(-1, 2):
                        for di in range(-1, 2):
                            if dk == 0 and (dj < 0 or (dj == 0 and di <= 0)):
                                continue
                            kk, jj, ii = k + dk, j + dj, i + di
                            if 0 <= kk < nz and 0 <= jj < ny and 0 <= ii < nx:
                                best = min(best, d[kk, jj, ii] + 1)
                d[k, j, i] = best
    return d


@njit(parallel=True, cache=True)
def _to_uint8(out, bg, alpha, result):
    """Composite premultiplied RGBA over ``bg`` and quantise to uint8."""
    h, w = out.shape[0], out.shape[1]
    for i in prange(h):
        for j in range(w):
            a = out[i, j, 3]
            for c in range(3):
                v = (out[i, j, c] + (1.0 - a) * bg[c]) * 255.0 + 0.5
                result[i, j, c] = min(max(v, 0.0), 255.0)
            if alpha:
                result[i, j, 3] = min(max(a * 255.0 + 0.5, 0.0), 255.0)


# ----------------------------------------------------------------------------- render
def _clip_array(clip_plane, what: str = "clip_plane") -> np.ndarray:
    clip = np.zeros((3, 3), dtype=np.float64)
    if clip_plane is None:
        return clip
    try:
        point, normal = clip_plane
        point = np.asarray(point, dtype=float)
        normal = np.asarray(normal, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be (point, normal), two 3-vectors in LPS mm") from None
    if point.shape != (3,) or normal.shape != (3,) or not np.all(np.isfinite([point, normal])):
        raise InputError(f"{what} must be (point, normal), two finite 3-vectors in LPS mm")
    norm = np.linalg.norm(normal)
    if norm == 0:
        raise InputError(f"{what}: the normal must not be zero")
    clip[0] = point
    clip[1] = normal / norm
    clip[2, 0] = 1.0
    return clip


@dataclass(frozen=True, eq=False)
class PreparedVolume:
    """A volume ready for repeated rendering: its voxels, grid and empty-space blocks.

    Build it with :func:`prepare_volume` and pass it to :func:`render` in place of the image to
    render several views of one volume (an orbit, say) without redoing this work.

    Attributes
    ----------
    image : SimpleITK.Image
        The volume (its origin, spacing and direction are used).
    voxels : ndarray of shape (Z, Y, X), float32
        Its intensities, C-contiguous (a view of the image's buffer when it is float32).
    block_min, block_max : ndarray of shape (ceil((Z-1)/B), ceil((Y-1)/B), ceil((X-1)/B))
        Intensity range of each block of ``B`` = :attr:`block_size` voxels per axis, extended
        by the voxels a trilinear sample in the block reads (``B + 1`` per axis).
    sample : ndarray of shape (N,)
        A regular subsample of the voxels for percentile windows.
    """

    image: sitk.Image
    voxels: np.ndarray
    block_min: np.ndarray
    block_max: np.ndarray
    sample: np.ndarray

    @property
    def block_size(self) -> int:
        """Voxels per axis of an empty-space block."""
        return 1 << _SHIFT

    def window(self, transfer: TransferFunction) -> tuple[float, float]:
        """Intensities mapped to 0 and 1 by ``transfer``'s window."""
        return transfer.intensity_window(self.sample)


def prepare_volume(image: sitk.Image) -> PreparedVolume:
    """Prepare ``image`` for :func:`render` (see :class:`PreparedVolume`).

    Raises
    ------
    InputError
        If the image is not a scalar 3-D volume or holds non-finite values.
    """
    if not isinstance(image, sitk.Image):
        raise InputError(f"render: expected a SimpleITK image, got {type(image).__name__}")
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError("render: the image must be a scalar 3-D volume")
    if image.GetPixelID() != sitk.sitkFloat32:
        image = sitk.Cast(image, sitk.sitkFloat32)
    voxels = np.ascontiguousarray(sitk.GetArrayViewFromImage(image))
    nb = [-((-max(n - 1, 1)) >> _SHIFT) for n in voxels.shape]
    bmin = np.empty(nb, dtype=np.float32)
    bmax = np.empty(nb, dtype=np.float32)
    _block_min_max(voxels, 1 << _SHIFT, bmin, bmax)
    if not (np.all(np.isfinite(bmin)) and np.all(np.isfinite(bmax))):
        raise InputError("render: the image holds NaN or infinite voxels")
    return PreparedVolume(image, voxels, bmin, bmax, _subsample(voxels).copy())


def render(
    image: sitk.Image | PreparedVolume,
    *,
    camera: Camera | None = Camera(),
    transfer: str | TransferFunction = "mri-skin",
    mode: str = "composite",
    clip_plane: tuple[Sequence[float], Sequence[float]] | None = None,
    size: tuple[int, int] = (512, 512),
    step_mm: float | None = None,
    shading: bool = True,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    termination: float = 0.99,
    alpha: bool = False,
) -> np.ndarray:
    """Render a volume by ray marching in physical space.

    Parameters
    ----------
    image : SimpleITK.Image or PreparedVolume
        Scalar 3-D volume with any origin, spacing and direction, or one prepared by
        :func:`prepare_volume` for repeated rendering.
    camera : Camera or None
        Orbit camera (LPS mm); ``None``: ``Camera()``.
    transfer : str or TransferFunction
        Preset name (:data:`TRANSFER_PRESETS`) or a transfer function; only its window is used
        in ``"mip"`` mode (grey levels of the windowed maximum).
    mode : {"composite", "mip"}
        Emission-absorption compositing or maximum-intensity projection.
    clip_plane : (point, normal) or None
        A plane in LPS mm; the half-space ``normal . (p - point) >= 0`` is kept (as VTK's
        clipping planes), the other is removed, showing the interior on the cut; the cut face
        is shaded with the plane's normal.
    size : (height, width)
        Image size in pixels.
    step_mm : float or None
        Sampling distance along rays in mm; ``None``: half the smallest voxel spacing.
    shading : bool
        Blinn-Phong shading with a headlight on the gradient (composite mode).
    background : (r, g, b)
        Background colour in [0, 1].
    termination : float
        Accumulated opacity at which a ray stops (early ray termination); 1 disables it.
    alpha : bool
        Return RGBA instead of RGB.

    Returns
    -------
    ndarray of shape (height, width, 3) or (height, width, 4), uint8
        Row 0 is the top of the image.
    """
    if mode not in ("composite", "mip"):
        raise InputError(f"render: mode must be 'composite' or 'mip', not {mode!r}")
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"render: size must be (height, width), not {size!r}") from None
    if h < 1 or w < 1:
        raise InputError(f"render: size must be positive, not {size!r}")
    tf = transfer if isinstance(transfer, TransferFunction) else transfer_function(transfer)
    if not (0.0 < termination <= 1.0):
        raise InputError(f"render: termination must lie in (0, 1], not {termination}")
    bg = np.asarray(background, dtype=np.float32)
    if bg.shape != (3,):
        raise InputError(f"render: background must be (r, g, b), not {background!r}")
    clip = _clip_array(clip_plane)
    volume = image if isinstance(image, PreparedVolume) else prepare_volume(image)
    spacing = np.array(volume.image.GetSpacing(), dtype=float)
    step = float(0.5 * spacing.min() if step_mm is None else step_mm)
    if not (step > 0 and np.isfinite(step)):
        raise InputError(f"render: step_mm must be positive, not {step_mm}")

    lo, hi = volume.window(tf)
    scale = 1.0 / (hi - lo)
    view = view_geometry(Camera() if camera is None else camera, volume.image)
    cam = np.array([view.eye, view.forward, view.right, view.up], dtype=np.float64)
    to_index = physical_to_index_matrix(volume.image)
    mat = np.ascontiguousarray(to_index[:3, :4])
    out = np.empty((h, w, 4), dtype=np.float32)
    mip = mode == "mip"
    table = tf.table(_LUT_SIZE)
    # opacity per unit_mm -> opacity per step
    table[:, 3] = 1.0 - np.power(1.0 - np.minimum(table[:, 3], 1.0 - 1e-7), step / tf.unit_mm)
    if mip:
        skip = np.zeros((1, 1, 1), dtype=np.int32)  # MIP leaps by block maxima instead
    else:
        occupied = _occupancy((volume.block_min - lo) * scale, (volume.block_max - lo) * scale,
                              table[:, 3])
        skip = _empty_reach(occupied)
    gmat = np.ascontiguousarray(to_index[:3, :3].T * (0.5 * scale))  # central differences
    shade = np.array([*_SHADING, 1.0 if shading else 0.0], dtype=np.float64)
    # dynamic scheduling of small row chunks: rows differ a lot in cost, and a thread whose
    # core is shared with another process must not hold up the frame
    previous = numba.set_parallel_chunksize(_ROW_CHUNK)
    try:
        _render_kernel(volume.voxels, lo, scale, skip, volume.block_max, _SHIFT, table, mat,
                       gmat, cam, view.orthographic, view.half_height, clip, step, shade,
                       float(termination), mip, out)
    finally:
        numba.set_parallel_chunksize(previous)
    result = np.empty((h, w, 4 if alpha else 3), dtype=np.uint8)
    _to_uint8(out, bg, bool(alpha), result)
    return result


def _empty_reach(occupied: np.ndarray, *, cap: int = 16) -> np.ndarray:
    """Per block, the chessboard distance (in blocks, at most ``cap``) to the nearest occupied
    block; 0 inside.

    Every block closer than that to an empty block is empty too, so a ray may leap over the
    whole cube of them at once.
    """
    return _chessboard_reach(np.ascontiguousarray(occupied), cap)


def _occupancy(bmin: np.ndarray, bmax: np.ndarray, opacity: np.ndarray) -> np.ndarray:
    """Blocks whose intensity range meets a non-zero opacity of the table."""
    nl = len(opacity) - 1
    positive = np.concatenate([[0], np.cumsum(opacity > 0)])  # prefix count of opaque entries
    lo = np.clip(np.floor(bmin * nl + 0.5).astype(np.int64), 0, nl)
    hi = np.clip(np.floor(bmax * nl + 0.5).astype(np.int64), 0, nl)
    return (positive[hi + 1] - positive[lo]) > 0


# ----------------------------------------------------------------------------- VTK reference
def render_vtk(
    image: sitk.Image,
    *,
    camera: Camera = Camera(),
    transfer: str | TransferFunction = "mri-skin",
    mode: str = "composite",
    size: tuple[int, int] = (512, 512),
    step_mm: float | None = None,
    shading: bool = True,
    threads: int | None = None,
    repeats: int = 1,
    clock: Callable[[], float] | None = None,
) -> tuple[np.ndarray, list[float]]:
    """The same scene rendered by VTK's ``vtkFixedPointVolumeRayCastMapper`` (offscreen).

    A reference for tests and benchmarks; VTK is an optional dependency (``pip install vtk``).
    The volume's direction and origin go into the volume's user matrix, the transfer function
    is converted to intensities through its window, and the shading coefficients, step length
    and opacity unit distance are those of :func:`render`.

    Parameters
    ----------
    mode : {"composite", "mip"}
        As :func:`render`; MIP maps the windowed maximum to grey with opacity 1.
    repeats : int
        Renders to time; the first includes VTK's gradient and min-max preprocessing, later
        ones orbit the camera by a tiny azimuth so that they are not cached images.
    clock : callable, optional
        Timer for the renders (default ``time.perf_counter``; ``time.process_time`` gives the
        CPU time of all threads).

    Returns
    -------
    rgb : ndarray of shape (height, width, 3), uint8
        The first render, row 0 at the top.
    seconds : list of float
        Time of each render by ``clock``.

    Raises
    ------
    ImportError
        If VTK is not installed.
    RuntimeError
        If VTK cannot open an offscreen render window.
    """
    import time

    import vtk

    clock = time.perf_counter if clock is None else clock
    from vtk.util import numpy_support

    if mode not in ("composite", "mip"):
        raise InputError(f"render_vtk: mode must be 'composite' or 'mip', not {mode!r}")
    tf = transfer if isinstance(transfer, TransferFunction) else transfer_function(transfer)
    h, w = (int(v) for v in size)
    spacing = np.array(image.GetSpacing(), dtype=float)
    step = float(0.5 * spacing.min() if step_mm is None else step_mm)
    arr = np.ascontiguousarray(sitk.GetArrayViewFromImage(image), dtype=np.float32)
    lo, hi = tf.intensity_window(arr)

    data = vtk.vtkImageData()
    nx, ny, nz = image.GetSize()
    data.SetDimensions(nx, ny, nz)
    data.SetSpacing(*spacing)
    data.SetOrigin(0.0, 0.0, 0.0)
    scalars = numpy_support.numpy_to_vtk(arr.reshape(-1), deep=True)
    data.GetPointData().SetScalars(scalars)
    user = vtk.vtkMatrix4x4()
    d = np.array(image.GetDirection(), dtype=float).reshape(3, 3)
    for r in range(3):
        for c in range(3):
            user.SetElement(r, c, d[r, c])
        user.SetElement(r, 3, image.GetOrigin()[r])

    colour = vtk.vtkColorTransferFunction()
    opacity = vtk.vtkPiecewiseFunction()
    if mode == "mip":  # grey levels of the windowed maximum, as render(mode="mip")
        colour.AddRGBPoint(lo, 0.0, 0.0, 0.0)
        colour.AddRGBPoint(hi, 1.0, 1.0, 1.0)
        opacity.AddPoint(lo, 1.0)
        opacity.AddPoint(hi, 1.0)
    else:
        for p, c, a in zip(tf.points, tf.colors, tf.opacities, strict=True):
            x = lo + p * (hi - lo)
            colour.AddRGBPoint(x, *c)
            opacity.AddPoint(x, a)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(colour)
    prop.SetScalarOpacity(opacity)
    prop.SetScalarOpacityUnitDistance(tf.unit_mm)
    prop.SetInterpolationTypeToLinear()
    ka, kd, ks, power = _SHADING
    prop.SetAmbient(ka)
    prop.SetDiffuse(kd)
    prop.SetSpecular(ks)
    prop.SetSpecularPower(power)
    if shading:
        prop.ShadeOn()
    else:
        prop.ShadeOff()

    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(data)
    mapper.SetSampleDistance(step)
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetImageSampleDistance(1.0)
    if mode == "mip":
        mapper.SetBlendModeToMaximumIntensity()
    if threads is not None:
        mapper.SetNumberOfThreads(int(threads))
    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)
    volume.SetUserMatrix(user)

    renderer = vtk.vtkRenderer()
    renderer.SetBackground(0.0, 0.0, 0.0)
    renderer.AddVolume(volume)
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.AddRenderer(renderer)
    window.SetSize(w, h)
    view = view_geometry(camera, image)
    vcam = renderer.GetActiveCamera()
    focal = view.eye + view.forward * float(np.linalg.norm(view.eye - _bounds(image)[0]))
    vcam.SetPosition(*view.eye)
    vcam.SetFocalPoint(*focal)
    vcam.SetViewUp(*view.up)
    if view.orthographic:
        vcam.ParallelProjectionOn()
        vcam.SetParallelScale(view.half_height)
    else:
        vcam.ParallelProjectionOff()
        vcam.SetViewAngle(math.degrees(2.0 * math.atan(view.half_height)))
    renderer.ResetCameraClippingRange()
    seconds = []
    first = None
    for k in range(max(1, repeats)):
        if k:
            vcam.Azimuth(1e-3)
        start = clock()
        window.Render()
        seconds.append(clock() - start)
        if first is None:
            if not window.IsCurrent() and window.GetGenericContext() is None:
                raise RuntimeError("VTK could not open an offscreen render window")
            grab = vtk.vtkWindowToImageFilter()
            grab.SetInput(window)
            grab.ReadFrontBufferOff()
            grab.Update()
            out = grab.GetOutput()
            pix = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars())
            first = np.flipud(pix.reshape(h, w, -1)[..., :3]).astype(np.uint8)
    window.Finalize()
    return first, seconds


# ----------------------------------------------------------------------------- output files
def _check_frame(rgb: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise InputError(f"{what}: expected a (H, W, 3|4) uint8 image, got {arr.shape} {arr.dtype}")
    return arr


def write_png(rgb: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write an (H, W, 3) or (H, W, 4) uint8 image as PNG, atomically."""
    import imageio.v3 as iio

    arr = _check_frame(rgb, f"PNG {path}")
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, arr, extension=".png")
    return Path(path)


def write_movie(
    frames: Sequence[np.ndarray],
    gif_path: str | os.PathLike[str],
    *,
    mp4_path: str | os.PathLike[str] | None = None,
    fps: float = 12,
) -> list[Path]:
    """Write frames as a looping GIF and optionally an H.264 MP4 (imageio-ffmpeg), atomically.

    Parameters
    ----------
    frames : sequence of ndarray of shape (H, W, 3), uint8
        All of the same size.
    gif_path : path-like
    mp4_path : path-like or None
    fps : float

    Returns
    -------
    list of pathlib.Path
        The written files.
    """
    import imageio.v2 as iio2
    import imageio.v3 as iio

    if not frames:
        raise InputError(f"movie {gif_path}: no frames")
    if not (fps > 0):
        raise InputError(f"movie {gif_path}: fps must be positive, not {fps}")
    stack = np.stack([_check_frame(f, f"movie {gif_path} frame")[..., :3] for f in frames])
    written = []
    with atomic_path(gif_path) as tmp:
        iio.imwrite(tmp, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    written.append(Path(gif_path))
    if mp4_path is not None:
        h, w = stack.shape[1:3]
        padded = np.pad(stack, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        with atomic_path(mp4_path) as tmp:
            writer = iio2.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                     pixelformat="yuv420p", macro_block_size=1)
            try:
                for frame in padded:
                    writer.append_data(frame)
            finally:
                writer.close()
        written.append(Path(mp4_path))
    return written
