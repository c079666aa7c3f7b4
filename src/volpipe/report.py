"""Quality-control figures: one PNG per function, drawn with matplotlib (Agg) and written atomically.

Slices are planes of the image grid (``[k, :, :]``, ``[:, j, :]``, ``[:, :, i]`` of the
``[z, y, x]`` array), drawn in millimetres with the grid's spacing so that anisotropic voxels keep
their shape; for an oblique grid these planes are oblique in LPS, and the panel titles say which
grid plane they show.  Every function takes ``size=(height, width)`` in pixels and returns the
written path.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from volpipe.io import InputError, atomic_path, same_geometry
from volpipe.render import Camera, TransferFunction, project_points, render, view_geometry
from volpipe.spatial import sitk_from_matrix

__all__ = [
    "segmentation_overlay",
    "registration_overlay",
    "skeleton_overlay",
    "weight_maps",
    "difference_image",
    "frame_montage",
    "leave_one_out_chart",
]

_DPI = 100
_PLANES = ("axial (grid k)", "coronal (grid j)", "sagittal (grid i)")
_NO_PRE_IMAGE = "#ffd400"  # yellow: outline of the reposed voxels without a pre-image (difference_image)


# ----------------------------------------------------------------------------- helpers
def _figure(size: tuple[int, int]) -> Figure:
    h, w = (int(v) for v in size)
    if h < 50 or w < 50:
        raise InputError(f"figure size must be at least 50 x 50 pixels, not {size!r}")
    fig = Figure(figsize=(w / _DPI, h / _DPI), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=_DPI, facecolor=fig.get_facecolor())
    return Path(path)


def _array(image: sitk.Image) -> np.ndarray:
    return sitk.GetArrayFromImage(image).astype(np.float32)


def _window(values: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    sample = values[mask] if mask is not None and mask.any() else values
    lo, hi = np.percentile(sample, (1.0, 99.5))
    return float(lo), float(hi if hi > lo else lo + 1.0)


def _planes(array: np.ndarray, spacing: Sequence[float], centre: Sequence[int]):
    """The three grid planes through ``centre`` (k, j, i): (2-D array, extent in mm) each."""
    sx, sy, sz = spacing
    k, j, i = (int(c) for c in centre)
    nz, ny, nx = array.shape[:3]
    return [
        (array[k], (0.0, nx * sx, ny * sy, 0.0)),
        (array[:, j], (0.0, nx * sx, nz * sz, 0.0)),
        (array[:, :, i], (0.0, ny * sy, nz * sz, 0.0)),
    ]


def _centre_of(mask: np.ndarray) -> tuple[int, int, int]:
    """Centroid voxel (k, j, i) of a mask, or the grid centre for an empty mask."""
    if not mask.any():
        return tuple(int(n // 2) for n in mask.shape)  # type: ignore[return-value]
    return tuple(int(round(c)) for c in np.argwhere(mask).mean(axis=0))  # type: ignore[return-value]


def _axes_grid(fig: Figure, rows: int, cols: int):
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    return axes


def _on_grid(image: sitk.Image, reference: sitk.Image, matrix: np.ndarray | None = None) -> sitk.Image:
    """``image`` sampled on ``reference``'s grid through physical space (optionally through
    ``matrix``, a reference-to-image 4x4 mapping, as a base -> pose transform)."""
    transform = sitk.Transform() if matrix is None else sitk_from_matrix(matrix)
    return sitk.Resample(image, reference, transform, sitk.sitkLinear, 0.0, sitk.sitkFloat32)


def _title(figures: Mapping[str, Any] | None) -> str:
    if not figures:
        return ""
    parts = []
    for key, value in figures.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            continue
        if key == "seconds":  # a timing, not a figure of the result: keeps the PNG reproducible
            continue
        parts.append(f"{key} {float(value):.4g}")
    return ", ".join(parts)


# ----------------------------------------------------------------------------- figures
def segmentation_overlay(
    image: sitk.Image,
    labels: sitk.Image,
    path: str | os.PathLike[str],
    *,
    names: Mapping[int, str] | None = None,
    size: tuple[int, int] = (400, 1200),
    title: str = "bone segmentation",
) -> Path:
    """Label contours over three orthogonal grid slices through the labels' centroid.

    Parameters
    ----------
    image : SimpleITK.Image
        Base-pose scan.
    labels : SimpleITK.Image
        Label map on the same grid (0 = background).
    path : path-like
        PNG to write.
    names : mapping of int to str, optional
        Label value -> name for the legend.
    size : (height, width)
        Pixels.
    """
    if not same_geometry(image, labels):
        raise InputError("segmentation_overlay: the label map must share the scan's grid")
    arr = _array(image)
    lab = sitk.GetArrayFromImage(labels).astype(np.int64)
    lo, hi = _window(arr)
    values = [int(v) for v in np.unique(lab) if v != 0]
    centre = _centre_of(lab > 0)
    fig = _figure(size)
    axes = _axes_grid(fig, 1, 3)
    colours = _colours(len(values))
    for ax, (plane, extent), (lab_plane, _), name in zip(
        axes[0], _planes(arr, image.GetSpacing(), centre), _planes(lab, image.GetSpacing(), centre),
        _PLANES, strict=True,
    ):
        ax.imshow(plane, cmap="gray", vmin=lo, vmax=hi, extent=extent, interpolation="nearest")
        for value, colour in zip(values, colours, strict=True):
            mask = (lab_plane == value).astype(float)
            if mask.any() and not mask.all():
                ax.contour(mask, levels=[0.5], colors=[colour], linewidths=1.0, extent=extent,
                           origin="upper")
        ax.set_title(name, fontsize=9)
    handles = [_patch(c, (names or {}).get(v, str(v))) for v, c in zip(values, colours, strict=True)]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=7,
                   frameon=False)
    fig.suptitle(f"{title} ({len(values)} labels)", fontsize=10)
    return _save(fig, path)


def registration_overlay(
    base: sitk.Image,
    pose: sitk.Image,
    path: str | os.PathLike[str],
    *,
    matrix: np.ndarray | None = None,
    transforms: Mapping[str, np.ndarray] | None = None,
    labels: sitk.Image | None = None,
    bone_labels: Mapping[str, int] | None = None,
    size: tuple[int, int] = (800, 1200),
    title: str = "registration",
) -> Path:
    """Magenta (base) / green (pose) overlays before and after registration.

    "Before" samples the pose scan on the base grid through physical space; "after" samples it
    through the base -> pose transform: one ``matrix`` for the whole grid, or per bone
    (``transforms`` bone -> 4x4 with ``labels`` and ``bone_labels`` bone -> label value) inside
    each bone's label, the rest as before.  Grey where the two agree.

    Parameters
    ----------
    base, pose : SimpleITK.Image
        Scans (any grids).
    path : path-like
    matrix : ndarray of shape (4, 4), optional
    transforms : mapping of str to ndarray of shape (4, 4), optional
    labels : SimpleITK.Image, optional
        Base-pose label map on the base grid.
    bone_labels : mapping of str to int, optional
    size : (height, width)
    """
    base_arr = _array(base)
    before = _array(_on_grid(pose, base))
    if matrix is not None:
        after = _array(_on_grid(pose, base, np.asarray(matrix, dtype=float)))
        focus = None
    elif transforms is not None:
        if labels is None or bone_labels is None:
            raise InputError("registration_overlay: per-bone transforms need labels and bone_labels")
        lab = sitk.GetArrayFromImage(labels)
        if lab.shape != base_arr.shape:
            raise InputError("registration_overlay: the label map must share the base grid")
        after = before.copy()
        for bone, m in transforms.items():
            if bone not in bone_labels:
                raise InputError(f"registration_overlay: bone {bone!r} has no label in bone_labels")
            inside = lab == bone_labels[bone]
            if inside.any():
                after[inside] = _array(_on_grid(pose, base, np.asarray(m, dtype=float)))[inside]
        focus = lab > 0
    else:
        raise InputError("registration_overlay: give a matrix or per-bone transforms")
    centre = _centre_of(focus if focus is not None else base_arr > _window(base_arr)[0])
    lo, hi = _window(base_arr)
    fig = _figure(size)
    axes = _axes_grid(fig, 2, 3)
    for row, (moving, label) in enumerate(((before, "before"), (after, "after"))):
        rms = float(np.sqrt(np.mean(((moving - base_arr) / (hi - lo)) ** 2)))
        planes_b = _planes(base_arr, base.GetSpacing(), centre)
        planes_m = _planes(moving, base.GetSpacing(), centre)
        for ax, (pb, extent), (pm, _), name in zip(axes[row], planes_b, planes_m, _PLANES,
                                                   strict=True):
            b = np.clip((pb - lo) / (hi - lo), 0, 1)
            m = np.clip((pm - lo) / (hi - lo), 0, 1)
            ax.imshow(np.stack([b, m, b], axis=-1), extent=extent, interpolation="nearest")
            ax.set_title(f"{label}: {name}", fontsize=9)
        axes[row, 0].set_ylabel(f"{label}\nnormalised RMS {rms:.3f}", fontsize=9)
    fig.suptitle(f"{title} (magenta: base, green: pose)", fontsize=10)
    return _save(fig, path)


def skeleton_overlay(
    image: sitk.Image,
    skeleton: Mapping[str, Any],
    path: str | os.PathLike[str],
    *,
    camera: Camera | None = None,
    transfer: str | TransferFunction = "mri-soft-tissue",
    size: tuple[int, int] = (512, 512),
    axis_mm: float = 8.0,
    rgb: np.ndarray | None = None,
) -> Path:
    """The fitted skeleton (joint centres, bone links, flexion axes) over a volume rendering.

    Parameters
    ----------
    image : SimpleITK.Image
        Base-pose scan, rendered with ``camera`` (or give the rendering as ``rgb``).
    skeleton : mapping
        ``skeleton.json`` record (joints with ``center``, ``parent``, ``child``, ``frame``).
    path : path-like
    camera, transfer : as :func:`volpipe.render.render` (default camera: ``Camera()``)
    size : (height, width)
        Pixels of the rendering and of the figure.
    axis_mm : float
        Half-length of the drawn flexion axes.
    rgb : ndarray of shape (height, width, 3), optional
        A rendering of ``image`` with ``camera`` at ``size``, to skip rendering again.
    """
    camera = Camera() if camera is None else camera
    joints = [j for j in skeleton.get("joints") or [] if "center" in j]
    if rgb is None:
        rgb = render(image, camera=camera, transfer=transfer, size=size)
    if rgb.shape[:2] != tuple(size):
        raise InputError(f"skeleton_overlay: rgb has shape {rgb.shape[:2]}, expected {tuple(size)}")
    view = view_geometry(camera, image)
    centres = np.array([j["center"] for j in joints], dtype=float).reshape(-1, 3)
    pix, _ = project_points(view, centres, size=size)
    by_child = {j["child"]: k for k, j in enumerate(joints)}
    fig = _figure(size)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.imshow(rgb, interpolation="nearest")
    ax.set_axis_off()
    for k, j in enumerate(joints):
        parent = by_child.get(j["parent"])
        if parent is not None:  # a bone between its proximal and distal joints
            ax.plot(pix[[parent, k], 0], pix[[parent, k], 1], "-", color="cyan", lw=1.5)
        axis = (j.get("frame") or {}).get("flexion") or j.get("axis")
        if axis is not None:
            a = np.asarray(axis, dtype=float)
            ends, _ = project_points(view, centres[k] + np.outer([-axis_mm, axis_mm], a), size=size)
            ax.plot(ends[:, 0], ends[:, 1], "-", color="yellow", lw=1.2)
        ax.plot(*pix[k], "o", color="red", ms=4)
        ax.annotate(j.get("name", ""), pix[k], fontsize=6, color="white",
                    xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(-0.5, size[1] - 0.5)
    ax.set_ylim(size[0] - 0.5, -0.5)
    return _save(fig, path)


def weight_maps(
    image: sitk.Image,
    weights: Any,
    path: str | os.PathLike[str],
    *,
    bones: Sequence[str] | None = None,
    n_bones: int = 4,
    plane: int | None = None,
    index: int | None = None,
    size: tuple[int, int] = (400, 1200),
) -> Path:
    """Skinning weights of a few bones over one grid slice of the base scan.

    Parameters
    ----------
    image : SimpleITK.Image
        Base-pose scan.
    weights : volpipe.weights.VoxelWeights
        Per-voxel weights on the scan's grid (``indices``, ``weights``: (Z, Y, X, K); ``bones``).
    path : path-like
    bones : sequence of str, optional
        Bones to show; default the ``n_bones`` bones with the most weight in the slice.
    plane : {0, 1, 2}, optional
        Grid plane: 0 axial ``[k]``, 1 coronal ``[:, j]``, 2 sagittal ``[:, :, i]``; default
        the plane (with ``index``) that cuts the most bones.
    index : int, optional
        Slice index; default the slice of ``plane`` that cuts the most bones.
    size : (height, width)
    """
    arr = _array(image)
    if tuple(weights.indices.shape[:3]) != arr.shape:
        raise InputError(
            f"weight_maps: weights grid {tuple(weights.indices.shape[:3])} differs from the scan "
            f"grid {arr.shape}"
        )
    if plane is None or index is None:
        best_plane, best_index = _most_bones_slice(weights, plane)
        plane = best_plane if plane is None else plane
        index = best_index if index is None else int(index)
    if plane not in (0, 1, 2):
        raise InputError(f"weight_maps: plane must be 0, 1 or 2, not {plane!r}")
    n = arr.shape[plane]
    index = int(index)
    if not 0 <= index < n:
        raise InputError(f"weight_maps: slice index {index} outside 0..{n - 1}")
    take = [slice(None)] * 3
    take[plane] = index
    idx = weights.indices[tuple(take)]
    w = weights.weights[tuple(take)]
    names = list(weights.bones)
    if bones is None:
        mass = np.array([w[idx == b].sum() for b in range(len(names))])
        order = [b for b in np.argsort(-mass, kind="stable") if mass[b] > 0][: max(1, n_bones)]
        bones = [names[b] for b in order] or names[:1]
    unknown = [b for b in bones if b not in names]
    if unknown:
        raise InputError(f"weight_maps: unknown bone(s) {unknown}; bones: {names}")
    grey = arr[tuple(take)]
    lo, hi = _window(arr)
    sx, sy, sz = image.GetSpacing()
    extent = [(0, arr.shape[2] * sx, arr.shape[1] * sy, 0), (0, arr.shape[2] * sx, arr.shape[0] * sz, 0),
              (0, arr.shape[1] * sy, arr.shape[0] * sz, 0)][plane]
    fig = _figure(size)
    axes = _axes_grid(fig, 1, len(bones))
    shown = None
    for ax, bone in zip(axes[0], bones, strict=True):
        field = np.where(idx == names.index(bone), w, 0.0).sum(axis=-1)
        ax.imshow(grey, cmap="gray", vmin=lo, vmax=hi, extent=extent, interpolation="nearest")
        shown = ax.imshow(np.ma.masked_less(field, 1e-3), cmap="inferno", vmin=0.0, vmax=1.0,
                          alpha=0.7, extent=extent, interpolation="nearest")
        ax.set_title(f"{bone} (max {field.max():.2f})", fontsize=9)
    if shown is not None:
        fig.colorbar(shown, ax=list(axes[0]), fraction=0.02, pad=0.01)
    fig.suptitle(f"skinning weights, {_PLANES[plane]} = {index}", fontsize=10)
    return _save(fig, path)


def _most_bones_slice(weights: Any, plane: int | None) -> tuple[int, int]:
    """The (plane, index) whose slice holds voxels dominated (weight > 0.9) by the most bones."""
    top = np.where(weights.weights[..., 0] > 0.9, weights.indices[..., 0].astype(np.int64), -1)
    n_bones = len(weights.bones)
    best = (-1, 0, 0)
    for axis in (0, 1, 2) if plane is None else (plane,):
        if axis not in (0, 1, 2):
            raise InputError(f"weight_maps: plane must be 0, 1 or 2, not {axis!r}")
        moved = np.moveaxis(top, axis, 0).reshape(top.shape[axis], -1)
        present = np.zeros((moved.shape[0], n_bones + 1), dtype=bool)
        rows = np.repeat(np.arange(moved.shape[0]), moved.shape[1])
        present[rows, moved.ravel() + 1] = True
        counts = present[:, 1:].sum(axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best[0]:
            best = (int(counts[k]), axis, k)
    return best[1], best[2]


def difference_image(
    reposed: sitk.Image,
    scan: sitk.Image,
    path: str | os.PathLike[str],
    *,
    figures: Mapping[str, Any] | None = None,
    valid: sitk.Image | None = None,
    size: tuple[int, int] = (800, 1200),
    title: str = "reposed vs scan",
) -> Path:
    """Reposed volume, scan and their difference on three grid slices, figures in the title.

    Parameters
    ----------
    reposed : SimpleITK.Image
        The base volume deformed to a scanned pose.
    scan : SimpleITK.Image
        That pose's scan; resampled through physical space onto ``reposed``'s grid if needed.
    path : path-like
    figures : mapping, optional
        Agreement figures (``volpipe.evaluate.compare_to_scan``) printed in the title; the
        normalised RMS difference is always printed.
    valid : SimpleITK.Image, optional
        Mask of the reposed voxels with a pre-image, on ``reposed``'s grid: the regions without
        one are outlined on the reposed slices.
    size : (height, width)

    Raises
    ------
    InputError
        If ``valid`` is not on ``reposed``'s grid.
    """
    a = _array(reposed)
    if valid is not None and not same_geometry(valid, reposed):
        raise InputError(f"difference_image: the valid mask (size {valid.GetSize()}) is not on the reposed "
                         f"volume's grid (size {reposed.GetSize()})")
    b = _array(scan if same_geometry(reposed, scan) else _on_grid(scan, reposed))
    lo, hi = _window(b)
    diff = (a - b) / (hi - lo)
    rms = float(np.sqrt(np.mean(diff**2)))
    centre = _centre_of(b > lo + 0.1 * (hi - lo))
    limit = max(float(np.percentile(np.abs(diff), 99.5)), 1e-6)
    fig = _figure(size)
    axes = _axes_grid(fig, 3, 3)
    spacing = reposed.GetSpacing()
    # the slices of the voxels without a pre-image, outlined on the reposed row
    holes = None if valid is None else [p for p, _ in _planes((_array(valid) == 0).astype(float), spacing, centre)]
    rows = (("reposed", a, "gray", lo, hi), ("scan", b, "gray", lo, hi),
            ("difference", diff, "RdBu_r", -limit, limit))
    for r, (label, arr, cmap, vmin, vmax) in enumerate(rows):
        for c, (plane, extent) in enumerate(_planes(arr, spacing, centre)):
            shown = axes[r, c].imshow(plane, cmap=cmap, vmin=vmin, vmax=vmax, extent=extent,
                                      interpolation="nearest")
            if r == 0:
                axes[r, c].set_title(_PLANES[c], fontsize=9)
                if holes is not None and holes[c].any() and not holes[c].all():
                    axes[r, c].contour(holes[c], levels=[0.5], colors=[_NO_PRE_IMAGE], linewidths=1.0,
                                       extent=extent, origin="upper")
        axes[r, 0].set_ylabel(label, fontsize=9)
    fig.colorbar(shown, ax=list(axes[2]), fraction=0.02, pad=0.01)
    lines = [f"{title}: normalised RMS {rms:.4f}"]
    lines += textwrap.wrap(_title(figures), width=max(40, size[1] // 7))  # about 7 px a character at 9 pt
    if holes is not None:
        lines.append("outlined in yellow on the reposed slices: voxels without a pre-image")
    fig.suptitle("\n".join(lines), fontsize=9)
    return _save(fig, path)


def frame_montage(
    frames: Sequence[np.ndarray],
    path: str | os.PathLike[str],
    *,
    n: int = 8,
    columns: int = 4,
    size: tuple[int, int] = (600, 1200),
    title: str = "animation",
) -> Path:
    """A montage of ``n`` animation frames picked evenly from first to last.

    Parameters
    ----------
    frames : sequence of ndarray of shape (H, W, 3), uint8
    path : path-like
    n, columns : int
        Frames shown and montage columns.
    size : (height, width)
    """
    if len(frames) == 0:
        raise InputError(f"frame_montage {path}: no frames")
    picks = np.unique(np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int))
    cols = max(1, min(columns, len(picks)))
    rows = -(-len(picks) // cols)
    fig = _figure(size)
    axes = _axes_grid(fig, rows, cols)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, k in zip(axes.ravel(), picks, strict=False):
        ax.imshow(np.asarray(frames[k]), interpolation="nearest")
        ax.set_title(f"frame {k}", fontsize=8)
    fig.suptitle(f"{title} ({len(frames)} frames)", fontsize=10)
    return _save(fig, path)


# the leave-one-out chart's panels: (figure key, axis label, higher is better)
_LOO_PANELS = (("ncc_smoothed", "smoothed NCC", True), ("ncc_smoothed_near_joints", "smoothed NCC near joints", True),
               ("bone_dice_mean", "bone Dice (mean)", True), ("skin_distance_mm", "skin distance (mm)", False))
_LOO_ROWS = {"all_angles": "all angles", "within_limits": "angles within limits", "registered": "registered"}


def leave_one_out_chart(
    record: Mapping[str, Any],
    path: str | os.PathLike[str],
    *,
    size: tuple[int, int] = (700, 1200),
    title: str = "leave one pose out",
) -> Path:
    """The leave-one-pose-out figures (``validation/leave-one-out.json``) per left-out pose: the
    agreement figures with its scan of each way of reaching it, and the bone centroids' distance
    to the registered ones; the clipped angles and the skipped poses are listed below.

    Parameters
    ----------
    record : mapping
        :func:`volpipe.validation.leave_one_pose_out`'s record (``poses``, ``skipped``).
    path : path-like
    size : (height, width)

    Raises
    ------
    InputError
        If a pose's record lacks the figures of a row (a file that is not leave-one-out's).
    """
    poses = dict(record.get("poses") or {})
    skipped = dict(record.get("skipped") or {})
    for pose, entry in poses.items():
        missing = [row for row in _LOO_ROWS if row not in entry.get("figures", {})]
        if missing:
            raise InputError(f"leave_one_out_chart {path}: pose {pose!r} has no figures for {missing} "
                             "(not a leave-one-out record?)")
    panels = [(key, label, higher) for key, label, higher in _LOO_PANELS
              if poses and all(key in entry["figures"]["registered"] for entry in poses.values())]
    fig = _figure(size)
    notes = [f"{pose}: clipped " + ", ".join(f"{joint} {axis} {angle:+.1f} deg" for joint, angles in clipped.items()
                                             for axis, angle in angles.items())
             for pose, entry in poses.items() if (clipped := entry.get("angles_beyond_limits_deg"))]
    notes += [f"{pose}: skipped ({reason})" for pose, reason in skipped.items()]
    if not poses:
        fig.text(0.5, 0.5, "no pose could be left out", ha="center", va="center", fontsize=12)
    else:
        axes = fig.subplots(1, len(panels) + 1, squeeze=False)[0]
        names = list(poses)
        x = np.arange(len(names))
        width = 0.8 / len(_LOO_ROWS)
        colours = _colours(len(_LOO_ROWS))
        for ax, (key, label, higher) in zip(axes, panels, strict=False):
            for r, (row, row_label) in enumerate(_LOO_ROWS.items()):
                values = [float(poses[p]["figures"][row][key]) for p in names]
                ax.bar(x + (r - 1) * width, values, width, color=colours[r], label=row_label)
            values = np.array([float(poses[p]["figures"][row][key]) for p in names for row in _LOO_ROWS])
            lo, hi = float(values.min()), float(values.max())
            pad = 0.1 * (hi - lo) + 1e-3 * max(abs(hi), 1e-3)
            ax.set_ylim(max(lo - pad, 0.0) if higher else 0.0, hi + pad)  # higher-is-better: zoomed
            ax.set_title(label + ("" if higher else ", lower is better"), fontsize=9)
        ax = axes[-1]
        for r, row in enumerate(("all_angles", "within_limits")):
            errors = [poses[p]["centroid_error_mm"].get(row, {}) for p in names]
            ax.bar(x + (r - 1) * width, [float(e.get("mean", np.nan)) for e in errors], width,
                   color=colours[r], label=_LOO_ROWS[row])
            ax.scatter(x + (r - 1) * width, [float(e.get("max", np.nan)) for e in errors], color="k", marker="_",
                       s=80, zorder=3)
        ax.set_title("bone centroid to registered (mm):\nbars mean, ticks max", fontsize=9)
        for ax in axes:
            ax.set_xticks(x, names, fontsize=8)
            ax.tick_params(axis="y", labelsize=8)
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    lines = [f"{title}: each pose reached from the joints and weights fitted without it"]
    lines += [line for note in notes for line in textwrap.wrap(note, width=max(40, size[1] // 7))]
    fig.suptitle("\n".join(lines), fontsize=9)
    if poses:
        fig.subplots_adjust(top=max(0.5, 0.9 - 0.03 * len(lines)), bottom=0.1, left=0.05, right=0.98, wspace=0.35)
    return _save(fig, path)


# ----------------------------------------------------------------------------- colours
def _colours(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(n)]


def _patch(colour, label: str):
    from matplotlib.patches import Patch

    return Patch(facecolor=colour, edgecolor=colour, label=label)
