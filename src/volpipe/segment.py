"""Bone label map of the base pose: body mask, seeded graph-cut bone segmentation, imports.

The bone segmentation follows Rhee et al. (2007, section 4.1): a graph cut (Boykov-Kolmogorov
max-flow, PyMaxflow) separates bone from not-bone in the base-pose image, from seed points placed
in each bone and in the background; the bone mask is then split into one label per bone by seeded
competition restricted to the mask.

Conventions: arrays are ``[z, y, x]``; seed points and every distance are physical (LPS mm, through
origin, spacing and direction).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import maxflow
import numpy as np
import SimpleITK as sitk
from scipy import ndimage as ndi
from skimage.segmentation import watershed

from volpipe.io import InputError, image_geometry, read_image, read_markups, same_geometry
from volpipe.skeleton import Skeleton
from volpipe.spatial import physical_to_continuous_index

__all__ = ["BACKGROUND", "body_mask", "skin_level", "tissue_threshold", "air_level", "segment_bones",
           "import_label_map", "read_seeds"]

#: Seed label of points that are not bone.
BACKGROUND = "background"

_METHODS = ("graphcut", "threshold")


# ----------------------------------------------------------------------------- body mask
_OPENING_MM = 2.0  # body_mask's default opening radius
_SLICE_AXES = (0, 1, 2)  # body_mask's default slice-hole axes


def body_mask(
    image: sitk.Image,
    *,
    threshold: float | None = None,
    smoothing_mm: float | None = None,
    opening_mm: float = _OPENING_MM,
    slice_axes: Sequence[int] = _SLICE_AXES,
    refine: bool = True,
    skin_level: float | None = None,
) -> sitk.Image:
    """Mask of the body (everything inside the skin).

    Parameters
    ----------
    image : SimpleITK.Image
        3-D scalar image (any pixel type).
    threshold : float, optional
        Intensity above which a voxel is tissue; default: Otsu's threshold of the logarithm of
        the smoothed image (which keeps dark soft tissue such as muscle inside the body).
    smoothing_mm : float, optional
        Standard deviation (mm) of the light Gaussian smoothing applied before thresholding;
        default: half the smallest voxel spacing.
    opening_mm : float
        Radius (mm, in steps of the smallest spacing) of the opening that detaches noise from
        the body before the largest component is taken; the component is then grown back by
        twice that radius inside the thresholded voxels.  0 disables it.
    slice_axes : sequence of int
        Array axes (``[z, y, x]`` order) along which holes are also filled slice by slice, so
        that dark tissue open to the edge of the field of view (a limb cut by the scan) is
        still inside the body.  ``()`` fills 3-D holes only.
    refine : bool
        With the default threshold, or with ``skin_level`` given, move the skin to half-way
        between the air level and the tissue under the skin (the low threshold alone puts it
        on the air side of the partial-volume ramp, where noise moves it most).
    skin_level : float, optional
        That half-way intensity (:func:`skin_level` of another image, so that two images that
        must be compared are cut at the same skin level); by default this image's own.

    Returns
    -------
    SimpleITK.Image
        uint8 mask (1 = body) on the grid of ``image`` (same size, spacing, origin, direction):
        the largest face-connected component above the threshold after the opening, with
        holes filled in 3-D and in every slice along
        ``slice_axes``.

    Raises
    ------
    InputError
        If the image is not 3-D or scalar, or if no voxel is above the threshold.
    """
    _check_scalar_3d(image, "body_mask")
    arr = _smoothed_array(image, smoothing_mm)
    threshold_given = threshold
    if threshold is None:
        threshold = _log_otsu(arr)
    mask = _unrefined_mask(arr, float(threshold), float(min(image.GetSpacing())), opening_mm, slice_axes)
    if refine and (threshold_given is None or skin_level is not None):
        spacing = np.asarray(image.GetSpacing(), dtype=float)[::-1]
        level = _skin_level(mask, arr, spacing) if skin_level is None else float(skin_level)
        if level is not None:
            mask = _refine_skin(mask, arr, spacing, level)
            mask = _fill_holes(_largest(mask), slice_axes)
    return _like(mask.astype(np.uint8), image)


def _check_scalar_3d(image: sitk.Image, what: str) -> None:
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(
            f"{what}: needs a 3-D scalar image, got {image.GetDimension()}-D with "
            f"{image.GetNumberOfComponentsPerPixel()} components"
        )


def _unrefined_mask(arr: np.ndarray, threshold: float, min_spacing: float, opening_mm: float,
                    slice_axes: Sequence[int]) -> np.ndarray:
    """:func:`body_mask` before the skin refinement, from the smoothed array."""
    tissue = arr > threshold
    if not tissue.any():
        raise InputError(f"body_mask: no voxel is above the threshold {threshold:g}")
    # noise punches holes in the thresholded tissue; filled first, they cannot seed the
    # erosion below from inside a finger
    tissue = ndi.binary_fill_holes(tissue)
    # an opening cuts bridges of noise (ghosting) between the body and the air; the largest
    # component is then grown back inside the thresholded voxels by the opening's radius
    cross = ndi.generate_binary_structure(3, 1)
    steps = max(1, int(round(opening_mm / min_spacing))) if opening_mm > 0 else 0
    opened = (
        ndi.binary_dilation(
            ndi.binary_erosion(tissue, structure=cross, iterations=steps),
            structure=cross, iterations=steps,
        ) & tissue
        if steps else tissue
    )
    core = opened if opened.any() else tissue
    core = _largest(core)
    if steps:
        core = ndi.binary_dilation(core, structure=cross, iterations=2 * steps, mask=tissue)
    for axis in slice_axes:
        if axis not in (0, 1, 2):
            raise InputError(f"body_mask: slice_axes must be array axes 0, 1 or 2, got {axis!r}")
    return _fill_holes(core, slice_axes)


def _largest(mask: np.ndarray) -> np.ndarray:
    """The largest face-connected component of ``mask``."""
    lab, n = ndi.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def _skin_level(mask: np.ndarray, arr: np.ndarray, spacing: np.ndarray) -> float | None:
    """Half-way level between the air's median and the median of the tissue two to four voxels
    under the skin of ``mask``; None when the mask has no such tissue or no air."""
    if mask.all() or not mask.any():
        return None
    h = float(spacing.max())
    depth = ndi.distance_transform_edt(mask, sampling=spacing)
    under = mask & (depth > 2 * h) & (depth <= 4 * h)
    if not under.any():
        return None
    return 0.5 * (float(np.median(arr[~mask])) + float(np.median(arr[under])))


def _refine_skin(mask: np.ndarray, arr: np.ndarray, spacing: np.ndarray, level: float) -> np.ndarray:
    """Move the skin to ``level``: within two voxels of the surface, voxels below it are dropped.

    The low (logarithmic) threshold that keeps dark tissue inside places the boundary in the
    air side of the partial-volume ramp.
    """
    if mask.all() or not mask.any():
        return mask
    depth = ndi.distance_transform_edt(mask, sampling=spacing)
    return mask & ~((depth <= 2 * float(spacing.max())) & (arr < level))


def skin_level(image: sitk.Image, *, smoothing_mm: float | None = None) -> float:
    """The skin intensity of :func:`body_mask`'s refinement for ``image`` (its default).

    Half-way between the air's median and the median of the tissue two to four voxels under the
    skin of the unrefined mask.  Give it, with :func:`tissue_threshold`, to the body masks of two
    images that must be compared (a scan and a volume reposed to it).

    Raises
    ------
    InputError
        If the image has no air or no tissue under a skin.
    """
    _check_scalar_3d(image, "skin_level")
    arr = _smoothed_array(image, smoothing_mm)
    mask = _unrefined_mask(arr, float(_log_otsu(arr)), float(min(image.GetSpacing())), _OPENING_MM, _SLICE_AXES)
    level = _skin_level(mask, arr, np.asarray(image.GetSpacing(), dtype=float)[::-1])
    if level is None:
        raise InputError("skin_level: the image has no air around the body or no tissue under its skin")
    return level


def _smoothed_array(image: sitk.Image, smoothing_mm: float | None) -> np.ndarray:
    sigma = 0.5 * float(min(image.GetSpacing())) if smoothing_mm is None else float(smoothing_mm)
    img = sitk.Cast(image, sitk.sitkFloat32)
    if sigma > 0:
        img = sitk.SmoothingRecursiveGaussian(img, sigma)
    return sitk.GetArrayFromImage(img)


def tissue_threshold(image: sitk.Image, *, smoothing_mm: float | None = None) -> float:
    """The intensity above which :func:`body_mask` counts a voxel as tissue (its default).

    Otsu's threshold of the logarithm of the lightly smoothed image.  Use the threshold of one
    scan for the body masks of two images that must be compared (a scan and a volume reposed to
    it), so that both are cut at the same level.
    """
    return float(_log_otsu(_smoothed_array(image, smoothing_mm)))


def air_level(image: sitk.Image, body: sitk.Image | None = None) -> float:
    """The intensity of the air around the body: the median of ``image`` outside ``body``.

    What a scan holds where there is nothing (noise of a magnitude MRI, -1000 in CT), and so the
    value to give the voxels of a volume deformed from it that have no pre-image, rather than 0,
    which in such a scan is neither air nor tissue.

    Parameters
    ----------
    image : SimpleITK.Image
        3-D scalar image.
    body : SimpleITK.Image, optional
        Its body mask on the same grid (non-zero inside); by default :func:`body_mask` of
        ``image``.

    Returns
    -------
    float
        The median of the raw intensities outside the body; the image's minimum when the body
        fills the whole field of view.

    Raises
    ------
    InputError
        If ``image`` is not 3-D and scalar, or ``body`` is on another grid.
    """
    _check_scalar_3d(image, "air_level")
    arr = sitk.GetArrayViewFromImage(image)
    if body is None:
        body = body_mask(image)
    elif not same_geometry(image, body):
        raise InputError(f"air_level: the body mask is not on the image's grid (image {image_geometry(image)}, "
                         f"body {image_geometry(body)})")
    air = sitk.GetArrayViewFromImage(body) == 0
    return float(np.median(arr[air])) if air.any() else float(arr.min())


def _fill_holes(mask: np.ndarray, slice_axes: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """``mask`` with its 3-D holes filled and then the 2-D holes of every slice along ``slice_axes``.

    Works on the mask's bounding box; a slice's hole is a background component of that slice
    that does not touch the slice's edge.
    """
    if not mask.any():
        return mask.copy()
    nz = np.argwhere(mask)
    lo, hi = nz.min(axis=0), nz.max(axis=0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    sub = ndi.binary_fill_holes(mask[box])
    for axis in slice_axes:
        structure = np.zeros((3, 3, 3), bool)
        plane = [slice(None)] * 3
        plane[axis] = 1
        structure[tuple(plane)] = ndi.generate_binary_structure(2, 1)
        lab, n = ndi.label(~sub, structure=structure)
        if n == 0:
            continue
        edge = np.zeros(n + 1, bool)
        for other in (a for a in range(3) if a != axis):
            edge[np.take(lab, 0, axis=other)] = True
            edge[np.take(lab, -1, axis=other)] = True
        edge[0] = True
        sub = sub | ~edge[lab]
    out = mask.copy()
    out[box] = sub
    return out


def _fill_capped(mask: np.ndarray, keep_out: np.ndarray | None = None) -> np.ndarray:
    """``mask`` with its 3-D holes filled, counting the grid's faces as closed.

    Where the mask touches a face of the grid (a bone cut by the field of view), the face is
    capped by the face slice with its 2-D holes filled, so that the marrow of a cut bone is a
    hole too; nothing else is filled slice by slice.  A hole holding a ``keep_out`` voxel (a
    background seed) is not filled.
    """
    if not mask.any():
        return mask.copy()
    nz = np.argwhere(mask)
    lo, hi = nz.min(axis=0), nz.max(axis=0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    sub = np.pad(mask[box], 1)
    for axis in range(3):
        for side, at_edge in ((0, lo[axis] == 0), (-1, hi[axis] == mask.shape[axis])):
            if not at_edge:
                continue
            inner = [slice(None)] * 3
            inner[axis] = 1 if side == 0 else -2
            cap = [slice(None)] * 3
            cap[axis] = 0 if side == 0 else -1
            sub[tuple(cap)] = ndi.binary_fill_holes(sub[tuple(inner)])
    filled = ndi.binary_fill_holes(sub)[1:-1, 1:-1, 1:-1]
    if keep_out is not None and keep_out[box].any():
        holes, _ = ndi.label(filled & ~mask[box])
        banned = np.unique(holes[keep_out[box]])
        filled &= ~np.isin(holes, banned[banned > 0])
    out = mask.copy()
    out[box] = filled
    return out


# ----------------------------------------------------------------------------- seeds
def read_seeds(
    path: str | os.PathLike[str],
    skeleton: Skeleton,
    *,
    image: sitk.Image | None = None,
) -> dict[str, np.ndarray]:
    """Read segmentation seed points from a 3D Slicer markups file.

    Parameters
    ----------
    path : path-like
        ``.mrk.json`` whose control-point labels are bone names or ``"background"``.
    skeleton : Skeleton
        The bones that need seeds.
    image : SimpleITK.Image, optional
        When given, every seed must lie inside this image's grid.

    Returns
    -------
    dict of str to ndarray of shape (N, 3)
        LPS mm points per bone name (and ``"background"`` when present).

    Raises
    ------
    InputError
        Naming the file: a label that is neither a bone nor ``"background"``, a bone without a
        seed, or a seed outside ``image``.
    """
    p = Path(path)
    points = read_markups(p, what="seed file")
    _check_seeds(points, skeleton, image, where=f"seed file {p}")
    return points


def _check_seeds(
    seeds: Mapping[str, np.ndarray],
    skeleton: Skeleton,
    image: sitk.Image | None,
    *,
    where: str,
) -> dict[str, np.ndarray]:
    """Validate seeds; return them as float arrays of shape (N, 3) (LPS mm)."""
    names = set(skeleton.names)
    unknown = sorted(set(seeds) - names - {BACKGROUND})
    if unknown:
        raise InputError(
            f"{where}: seed labels {unknown} are neither bones of the skeleton "
            f"({', '.join(skeleton.names)}) nor {BACKGROUND!r}"
        )
    out: dict[str, np.ndarray] = {}
    for key, value in seeds.items():
        arr = np.atleast_2d(np.asarray(value, dtype=float))
        if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
            raise InputError(f"{where}: seeds of {key!r} must be finite points of shape (N, 3)")
        out[key] = arr
    missing = [n for n in skeleton.names if n not in out or len(out[n]) == 0]
    if missing:
        raise InputError(f"{where}: bones {missing} have no seed point")
    if image is not None:
        size = np.asarray(image.GetSize(), dtype=float)
        for key, arr in out.items():
            idx = physical_to_continuous_index(image, arr)
            outside = np.any((idx < -0.5) | (idx > size - 0.5), axis=1)
            if outside.any():
                bad = arr[np.argmax(outside)]
                raise InputError(
                    f"{where}: {int(outside.sum())} seed(s) of {key!r} lie outside the image "
                    f"(e.g. LPS {np.round(bad, 2).tolist()} mm)"
                )
    return out


def _seed_voxels(image: sitk.Image, points: np.ndarray) -> np.ndarray:
    """Nearest voxel indices ``[z, y, x]`` (shape (N, 3)) of physical points inside ``image``."""
    idx = np.rint(physical_to_continuous_index(image, points)).astype(int)
    idx = np.clip(idx, 0, np.asarray(image.GetSize()) - 1)
    return idx[:, ::-1]


# ----------------------------------------------------------------------------- segmentation
def segment_bones(
    image: sitk.Image,
    skeleton: Skeleton,
    seeds: Mapping[str, np.ndarray],
    *,
    method: str = "graphcut",
    body: sitk.Image | None = None,
    smoothness: float = 0.25,
    seed_radius_mm: float | None = None,
    cortex_mm: float | None = None,
    cortex_sigma_mm: float = 0.0,
) -> sitk.Image:
    """Label every bone of ``skeleton`` in ``image`` from seed points.

    Parameters
    ----------
    image : SimpleITK.Image
        Base-pose MRI (3-D scalar).
    skeleton : Skeleton
        Bones and their label values.
    seeds : mapping of str to array of shape (N, 3)
        LPS mm seed points: at least one per bone (inside that bone's marrow), and optionally
        ``"background"`` points in soft tissue.
    method : {"graphcut", "threshold"}
        How the bright bone interiors (marrow) are found.  ``"graphcut"``: a Boykov-Kolmogorov
        min cut (PyMaxflow) of bone versus not-bone; the data term adds the log-likelihood
        ratio of the intensity under histograms learnt around the bone seeds and around the
        background seeds and skin, and the log-odds of two geodesic arrival times (fast
        marching): from the bone seeds, slowed by edges and by dark (cortex) voxels, and from
        the background seeds and body surface, slowed by edges; boundary capacities are
        ``smoothness * exp(-dI^2 / 2 sigma^2) * h_min / h``; seeds are hard constraints and
        outside the body is background.  ``"threshold"``: a marker-controlled watershed of the
        gradient magnitude from the bone and background seeds, thresholded between the dark
        level and the marrow level.
    body : SimpleITK.Image, optional
        Body mask (default :func:`body_mask`); outside it is background.
    smoothness : float
        Weight of the boundary term of the graph cut relative to the data terms.
    seed_radius_mm : float, optional
        Radius of the balls around the seeds whose intensities train the models (the bone
        model takes only the bright voxels of its balls connected to the seeds); default 1.5
        times the largest spacing.
    cortex_mm : float, optional
        Largest thickness (mm) of the dark cortical shell added around the bright interior
        found by the cut; default ``max(2.5, 3 * largest spacing)``.
    cortex_sigma_mm : float
        Gaussian smoothing (mm) of the intensities used to find the cortical shell; 0 (the
        default) keeps the thin shell from widening by blur.

    Returns
    -------
    SimpleITK.Image
        Label map (uint8, or uint16 for labels above 255) on the grid of ``image``: 0 for
        background, the skeleton's label for each bone.

    Notes
    -----
    After the interiors: only components holding a bone seed are kept and their holes filled
    (a hole holding a background seed is not); the dark cortical shell is added (see
    ``_cortex``: a signal-void core, then a partial-volume band decided by a second small
    graph cut against the local level of the tissue outside), with the partial-volume layer
    between the interior and the shell (see ``_inner_layer``); the bone mask is split among
    the bones by seeded competition (a watershed of the interiors' negated distance map from
    the seeds, then growth of each labelled interior through the rest of the mask), so that
    every connected component carries exactly one bone and bone voxels no seed reaches are
    dropped; each bone is closed by one voxel and hole-filled.

    Raises
    ------
    InputError
        For an unknown method, unknown seed labels, a bone without a seed, seeds outside the
        image, bone seeds far outside the body, or a body mask on another grid.
    """
    if method not in _METHODS:
        raise InputError(f"segment_bones: unknown method {method!r}; use one of {_METHODS}")
    pts = _check_seeds(seeds, skeleton, image, where="segment_bones seeds")
    spacing_zyx = np.asarray(image.GetSpacing(), dtype=float)[::-1]
    hmax = float(spacing_zyx.max())
    r_seed = 1.5 * hmax if seed_radius_mm is None else float(seed_radius_mm)
    r_cortex = max(2.5, 3.0 * hmax) if cortex_mm is None else float(cortex_mm)

    inside = (
        sitk.GetArrayFromImage(body_mask(image)) if body is None else sitk.GetArrayFromImage(body)
    ).astype(bool)
    if inside.shape != sitk.GetArrayViewFromImage(image).shape:
        raise InputError("segment_bones: the body mask is not on the image's grid")
    intensity = _normalised(image, inside, sigma_mm=0.5 * hmax)

    bone_vox = {name: _seed_voxels(image, pts[name]) for name in skeleton.names}
    all_bone = np.concatenate(list(bone_vox.values()))
    bg_vox = _seed_voxels(image, pts[BACKGROUND]) if BACKGROUND in pts else np.zeros((0, 3), int)
    # a bone seed just off an imperfect body mask joins the body; one far off it is a mistake
    off_body = ndi.distance_transform_edt(~inside, sampling=spacing_zyx) if not inside.all() \
        else np.zeros(inside.shape)
    for name, vox in bone_vox.items():
        far = off_body[tuple(vox.T)] > 3.0 * hmax
        if far.any():
            raise InputError(
                f"segment_bones seeds: {int(far.sum())} seed(s) of bone {name!r} lie outside "
                f"the body (more than {3.0 * hmax:.1f} mm from the body mask)"
            )
    bone_seed_mask = _balls(inside.shape, all_bone, spacing_zyx, hmax * 0.75)
    inside = inside | bone_seed_mask
    bg_seed_mask = _balls(inside.shape, bg_vox, spacing_zyx, hmax * 0.75) & ~bone_seed_mask
    surface = inside & ~ndi.binary_erosion(inside)

    # intensity models from the seeds' neighbourhoods (and the skin band for the background)
    depth = ndi.distance_transform_edt(inside, sampling=spacing_zyx)
    skin_band = inside & (depth <= 1.5 * hmax)
    bone_train = _marrow_sample(
        intensity, bone_seed_mask, _balls(inside.shape, all_bone, spacing_zyx, r_seed) & inside,
        body_low=float(np.percentile(intensity[inside], 25.0)),
    )
    bg_train = (_balls(inside.shape, bg_vox, spacing_zyx, r_seed) | skin_band) & inside
    bg_train &= ~bone_train
    llr = _log_likelihood_ratio(intensity, intensity[bone_train], intensity[bg_train])

    if method == "graphcut":
        # the bone front is slowed by dark voxels (the cortex) as well as by edges; the
        # background front, which must cross dark muscle and tendons, by edges only
        dark = float(np.percentile(intensity[inside], 1.0))
        marrow = float(np.percentile(intensity[bone_train], 25.0))
        t_bone = _geodesic(
            _edge_speed(intensity, image, inside, dark_below=0.5 * (dark + marrow),
                        dark_level=dark),
            bone_seed_mask, image,
        )
        # the background front starts on the body surface and crosses the skin's own edge
        # (air to tissue) freely
        bg_speed = _edge_speed(intensity, image, inside)
        bg_speed[inside & (depth <= 1.5 * hmax)] = 1.0
        t_bg = _geodesic(bg_speed, bg_seed_mask | surface, image)
        p_geo = np.clip(t_bg / np.maximum(t_bone + t_bg, 1e-12), 1e-3, 1 - 1e-3)
        logit = np.clip(llr, -3.0, 3.0) + np.log(p_geo / (1.0 - p_geo))
        # the cut runs on the box of the voxels that could be bone (elsewhere the data term
        # alone makes them background by a margin of e^2.5)
        roi = _bbox((logit > -2.5) & inside | bone_seed_mask, pad=2)
        interior = np.zeros_like(inside)
        interior[roi] = _graph_cut(
            intensity[roi], logit[roi], spacing_zyx, inside[roi],
            bone=bone_seed_mask[roi], background=bg_seed_mask[roi], smoothness=smoothness,
        )
    else:
        interior = _threshold_interior(
            intensity, image, inside,
            bone=bone_seed_mask, background=bg_seed_mask | skin_band, train=bone_train,
        )
    interior = _fill_capped(_components_with(interior, bone_seed_mask), bg_seed_mask) & inside
    cortex = _cortex(
        _normalised(image, inside, sigma_mm=cortex_sigma_mm), interior, inside, spacing_zyx,
        r_cortex,
    )
    between = _inner_layer(interior, cortex, spacing_zyx)
    bones = _fill_capped(interior | cortex | between, bg_seed_mask) & inside & ~bg_seed_mask

    labels = _split(bones, interior, inside & ~bg_seed_mask, bone_vox, skeleton, spacing_zyx, hmax)
    dtype = np.uint8 if max(skeleton.labels.values()) < 256 else np.uint16
    return _like(labels.astype(dtype), image)


def _marrow_sample(
    intensity: np.ndarray, seeds: np.ndarray, ball: np.ndarray, *, body_low: float
) -> np.ndarray:
    """The voxels that train the bone's intensity model: those of ``ball`` (the balls around
    the seeds) connected to the seeds through voxels brighter than halfway between
    ``body_low`` (the body's lower quartile, the darker soft tissue) and the seeds' median.

    So the sample is the marrow, without the cortex or the tissue beyond it where the ball is
    wider than the bone (coarse voxels, small bones).  When that leaves fewer voxels than half
    the seeds' own, the whole ball is kept.
    """
    level = float(np.median(intensity[seeds]))
    bright = ball & (intensity > 0.5 * (body_low + level))
    sample = _components_with(bright | seeds, seeds) & ball
    return sample if sample.sum() >= 0.5 * seeds.sum() else ball


def _threshold_interior(
    intensity: np.ndarray,
    image: sitk.Image,
    inside: np.ndarray,
    *,
    bone: np.ndarray,
    background: np.ndarray,
    train: np.ndarray,
) -> np.ndarray:
    """Bright interiors by threshold, seeds and watershed (the ``"threshold"`` method).

    A marker-controlled watershed, from the bone seeds (one basin) and the background seeds and
    skin (another), of the gradient magnitude plus a darkness term (below the threshold) puts
    its dams on the walls of the cortex even where partial volume makes it faint; the bone
    basin is then thresholded halfway between the body's dark level (1st percentile: the
    cortex) and the lower quartile of the bone seeds' neighbourhoods.
    """
    img = sitk.GetImageFromArray(intensity.astype(np.float32))
    img.CopyInformation(image)
    grad = sitk.GetArrayFromImage(sitk.GradientMagnitude(img)).astype(np.float64)
    dark = float(np.percentile(intensity[inside], 1.0))
    marrow = float(np.percentile(intensity[train], 25.0)) if train.any() else 1.0
    tau = 0.5 * (dark + marrow)
    # dark voxels are walls too, so the middle of a cortex (flat, dark) still dams the flood
    g90 = max(float(np.percentile(grad[inside], 90.0)), 1e-9)
    elevation = grad / g90 + np.clip(tau - intensity, 0.0, None) / max(tau - dark, 1e-9)
    markers = np.zeros(intensity.shape, np.int32)
    markers[background & inside] = 2
    markers[bone] = 1
    basins = watershed(elevation, markers=markers, mask=inside)
    return ((basins == 1) & (intensity > tau)) | bone


def _normalised(image: sitk.Image, inside: np.ndarray, *, sigma_mm: float) -> np.ndarray:
    """Intensities smoothed by a Gaussian of ``sigma_mm`` (0: none) and scaled so that the
    body's 1st-99th percentiles map to 0-1 (clipped to [-0.5, 1.5])."""
    img = sitk.Cast(image, sitk.sitkFloat32)
    if sigma_mm > 0:
        img = sitk.SmoothingRecursiveGaussian(img, sigma_mm)
    arr = sitk.GetArrayFromImage(img).astype(np.float64)
    lo, hi = np.percentile(arr[inside], [1.0, 99.0]) if inside.any() else (arr.min(), arr.max())
    return np.clip((arr - lo) / max(hi - lo, 1e-12), -0.5, 1.5)


def _balls(shape: tuple[int, ...], centers: np.ndarray, spacing: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask of the voxels within ``radius`` mm of any of the voxel ``centers`` (z, y, x)."""
    mask = np.zeros(shape, bool)
    if len(centers) == 0:
        return mask
    half = np.floor(radius / spacing).astype(int)
    offs = np.stack(
        np.meshgrid(*[np.arange(-h, h + 1) for h in half], indexing="ij"), axis=-1
    ).reshape(-1, 3)
    offs = offs[np.linalg.norm(offs * spacing, axis=1) <= radius + 1e-9]
    pts = (np.asarray(centers)[:, None, :] + offs[None]).reshape(-1, 3)
    ok = np.all((pts >= 0) & (pts < np.asarray(shape)), axis=1)
    mask[tuple(pts[ok].T)] = True
    return mask


def _log_likelihood_ratio(values: np.ndarray, bone: np.ndarray, background: np.ndarray) -> np.ndarray:
    """log p(I | bone) - log p(I | background) from smoothed histograms of the two samples."""
    bins = np.linspace(-0.5, 1.5, 81)
    width = bins[1] - bins[0]

    def density(sample: np.ndarray) -> np.ndarray:
        h = np.histogram(sample, bins)[0].astype(float)
        h = ndi.gaussian_filter1d(h, 0.04 / width, mode="constant")
        h = h / max(h.sum(), 1.0)
        return h + 1e-3 / len(h)

    k = np.clip(np.digitize(values, bins) - 1, 0, len(bins) - 2)
    return np.log(density(bone)[k]) - np.log(density(background)[k])


def _edge_speed(
    intensity: np.ndarray,
    image: sitk.Image,
    inside: np.ndarray,
    *,
    dark_below: float | None = None,
    dark_level: float = 0.0,
) -> np.ndarray:
    """Front speed of the geodesic distances: slow across strong intensity gradients and, when
    ``dark_below`` is given, in voxels darker than it (down to a tenth of the speed at
    ``dark_level``), so that a front started in the marrow stops at the dark cortex."""
    img = sitk.GetImageFromArray(intensity.astype(np.float32))
    img.CopyInformation(image)
    grad = sitk.GetArrayFromImage(sitk.GradientMagnitude(img)).astype(np.float64)
    g0 = max(float(np.percentile(grad[inside], 90.0)), 1e-9) if inside.any() else 1.0
    cost = 1.0 + np.minimum((grad / g0) ** 2, 100.0)
    if dark_below is not None and dark_below > dark_level:
        cost += (3.0 * np.clip(dark_below - intensity, 0.0, None) / (dark_below - dark_level)) ** 2
    speed = 1.0 / cost
    speed[~inside] = 1e-3
    return speed


_GEODESIC_VOXELS = 250_000
_EDGE_LAYERS = 3
_EDGE_SMOOTHNESS = 0.25
_BEYOND_LAYERS = 3.0


def _geodesic(speed: np.ndarray, sources: np.ndarray, reference: sitk.Image) -> np.ndarray:
    """Arrival time (mm / speed) of a fast-marching front started at ``sources``.

    Large grids are binned (block means of the speed) to at most about 250 000 voxels for the
    march and the times interpolated back; the result is a soft feature, not a boundary.
    """
    big = 1e6
    if not sources.any():
        return np.full(speed.shape, big)
    img = sitk.GetImageFromArray(speed.astype(np.float32))
    img.CopyInformation(reference)
    factor = max(1, int(np.ceil((speed.size / _GEODESIC_VOXELS) ** (1.0 / 3.0))))
    coarse = sitk.BinShrink(img, [factor] * 3) if factor > 1 else img
    shape_xyz = np.asarray(coarse.GetSize())
    pts = np.unique(np.minimum(np.argwhere(sources)[:, ::-1] // factor, shape_xyz - 1), axis=0)
    fm = sitk.FastMarchingImageFilter()
    fm.SetTrialPoints([tuple(int(v) for v in p) for p in pts])
    fm.SetStoppingValue(big)
    t = fm.Execute(coarse)
    if factor > 1:
        t = sitk.Resample(t, img, sitk.Transform(), sitk.sitkLinear, big, sitk.sitkFloat32,
                          True)
    return np.minimum(sitk.GetArrayFromImage(t).astype(np.float64), big)


def _graph_cut(
    intensity: np.ndarray,
    logit: np.ndarray,
    spacing: np.ndarray,
    inside: np.ndarray,
    *,
    bone: np.ndarray,
    background: np.ndarray,
    smoothness: float,
) -> np.ndarray:
    """Binary min cut (PyMaxflow): True where bone.

    Data costs are ``-log sigmoid(+-logit)``; boundary capacities between face neighbours are
    ``smoothness * exp(-dI^2 / 2 sigma^2) * h_min / h`` with ``sigma`` the RMS neighbour
    difference inside the body and ``h`` the spacing along the edge.
    """
    cost_bone = np.logaddexp(0.0, -logit)
    cost_bg = np.logaddexp(0.0, logit)
    hard = 1e9
    cost_bone[~inside | background] = hard
    cost_bg[bone] = hard
    cost_bone[bone] = 0.0

    diffs = []
    for ax in range(3):
        d = np.diff(intensity, axis=ax)
        both = inside[_cut(ax, 0)] & inside[_cut(ax, 1)]
        diffs.append(d[both])
    all_d = np.concatenate(diffs) if diffs else np.zeros(1)
    sigma = max(float(np.sqrt(np.mean(all_d**2))), 1e-6)

    graph = maxflow.Graph[float]()
    nodes = graph.add_grid_nodes(intensity.shape)
    for ax in range(3):
        w = np.zeros(intensity.shape)
        d = np.diff(intensity, axis=ax)
        w[_cut(ax, 0)] = smoothness * np.exp(-(d**2) / (2 * sigma**2)) * spacing.min() / spacing[ax]
        structure = np.zeros((3, 3, 3))
        centre = [1, 1, 1]
        centre[ax] = 2
        structure[tuple(centre)] = 1.0
        graph.add_grid_edges(nodes, weights=w, structure=structure, symmetric=True)
    # source = bone: a node left on the source side pays its sink capacity (the cost of bone)
    graph.add_grid_tedges(nodes, cost_bg, cost_bone)
    graph.maxflow()
    return ~graph.get_grid_segments(nodes)


def _cut(axis: int, shift: int) -> tuple[slice, ...]:
    """Slices selecting the first (shift 0) or second (shift 1) voxel of each pair along ``axis``."""
    sl = [slice(None)] * 3
    sl[axis] = slice(0, -1) if shift == 0 else slice(1, None)
    return tuple(sl)


def _bbox(mask: np.ndarray, *, pad: int | Sequence[int] = 0) -> tuple[slice, ...]:
    """Slices of the bounding box of ``mask`` grown by ``pad`` voxels (clipped to the grid)."""
    if not mask.any():
        return tuple(slice(0, 0) for _ in mask.shape)
    nz = np.argwhere(mask)
    p = np.broadcast_to(np.asarray(pad, dtype=int), (mask.ndim,))
    lo = np.maximum(nz.min(axis=0) - p, 0)
    hi = np.minimum(nz.max(axis=0) + 1 + p, mask.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def _components_with(mask: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """The face-connected components of ``mask`` that contain a marker voxel."""
    lab, _ = ndi.label(mask)
    keep = np.unique(lab[markers & mask])
    keep = keep[keep > 0]
    return np.isin(lab, keep)


def _cortex(
    intensity: np.ndarray,
    interior: np.ndarray,
    inside: np.ndarray,
    spacing: np.ndarray,
    max_mm: float,
) -> np.ndarray:
    """The dark cortical shell around ``interior`` (at most ``max_mm`` thick).

    1. Core: voxels within ``max_mm`` of the interior darker than halfway between the cortex
       level (5th percentile of that band: cortical bone gives almost no MR signal) and the
       body's lower quartile (the darker soft tissue), connected to the interior through
       such voxels.
    2. Edge: the partial-volume layer one voxel outside the core, kept where darker than
       halfway between the cortex level (5th percentile of the band) and the level of the
       tissue just outside (a Gaussian-weighted local mean over the two voxels beyond), so the
       shell ends at half cortex whether muscle or fat lies outside.
    """
    if not interior.any():
        return interior
    body_low = float(np.percentile(intensity[inside], 25.0))
    reach = max_mm + (_EDGE_LAYERS + 4) * float(spacing.max())
    box = _bbox(interior, pad=np.ceil(reach / spacing).astype(int))
    out = np.zeros_like(interior)
    out[box] = _cortex_in_box(intensity[box], interior[box], inside[box], spacing, max_mm,
                              body_low)
    return out


def _cortex_in_box(
    intensity: np.ndarray,
    interior: np.ndarray,
    inside: np.ndarray,
    spacing: np.ndarray,
    max_mm: float,
    body_low: float,
) -> np.ndarray:
    """:func:`_cortex` on a box around the interior; ``body_low``: the body's lower quartile."""
    dist = ndi.distance_transform_edt(~interior, sampling=spacing)
    near = inside & (dist > 0) & (dist <= max_mm)
    if near.sum() < 10:
        return np.zeros_like(interior)
    values = intensity[near]
    dark = float(np.percentile(values, 5.0))
    low = 0.5 * (dark + body_low)
    candidate = near & (intensity < low)
    core = _components_with(candidate, ndi.binary_dilation(interior) & candidate)
    solid = interior | core
    hmax = float(spacing.max())
    sigma = hmax / spacing
    ring = ndi.binary_dilation(solid) & ~solid
    band = ndi.binary_dilation(solid, iterations=_EDGE_LAYERS) & ~solid & near
    out_dist = ndi.distance_transform_edt(~solid, sampling=spacing)
    beyond = inside & (out_dist <= _BEYOND_LAYERS * hmax) & ~ring & ~solid
    weight = ndi.gaussian_filter(beyond.astype(np.float64), sigma, mode="constant")
    level = ndi.gaussian_filter(np.where(beyond, intensity, 0.0), sigma, mode="constant")
    soft = np.where(weight > 1e-3, level / np.maximum(weight, 1e-12), dark + 1.0)
    soft = np.maximum(soft, dark + 1e-3)
    if not band.any():
        return core
    # a small graph cut decides the partial-volume band: bone where darker than halfway
    # between the cortex and the local outside level, with boundaries drawn to the edges
    lo = np.maximum(np.argwhere(band).min(axis=0) - 1, 0)
    hi = np.minimum(np.argwhere(band).max(axis=0) + 2, band.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    logit = 4.0 * (0.5 * (dark + soft[box]) - intensity[box]) / (soft[box] - dark)
    cut = _graph_cut(
        intensity[box], np.clip(logit, -4.0, 4.0), spacing, inside[box],
        bone=solid[box], background=~(band[box] | solid[box]), smoothness=_EDGE_SMOOTHNESS,
    )
    out = core.copy()
    out[box] |= cut & band[box]
    return out


def _inner_layer(interior: np.ndarray, cortex: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    """The partial-volume layer between the bright interior and the dark shell.

    Voxels that are face neighbours of the interior and of a cortex voxel lying further out
    (farther from the interior by at least half the finest spacing), so that a gap in a shell
    that is one voxel thin (coarse voxels) is not taken for the layer inside it.
    """
    out = np.zeros_like(interior)
    if not interior.any() or not cortex.any():
        return out
    # the layer and the cortex voxels beside it lie within two voxels of the interior, and
    # their nearest interior voxel is in the interior's box
    box = _bbox(interior, pad=2)
    inner, shell = interior[box], cortex[box]
    depth = ndi.distance_transform_edt(~inner, sampling=spacing)
    candidate = ndi.binary_dilation(inner) & ~inner & ~shell
    step = 0.5 * float(spacing.min())
    outward = np.zeros_like(inner)
    for ax in range(3):
        for near, far in ((_cut(ax, 0), _cut(ax, 1)), (_cut(ax, 1), _cut(ax, 0))):
            outward[near] |= candidate[near] & shell[far] & (depth[far] >= depth[near] + step)
    out[box] = outward
    return out


def _split(
    bones: np.ndarray,
    interior: np.ndarray,
    inside: np.ndarray,
    bone_vox: Mapping[str, np.ndarray],
    skeleton: Skeleton,
    spacing: np.ndarray,
    hmax: float,
) -> np.ndarray:
    """One label per bone inside the bone mask, by seeded competition.

    The bright interiors are split among the seeds by a watershed of their negated distance
    map (touching interiors part at their narrowest neck); every other bone voxel (the
    cortex) then joins the labelled interior that reaches it first inside the mask (a watershed
    of the distance to the interiors), so the dark wall between two marrows is shared at its
    middle.  Each label is closed (one-voxel notches) and its holes are filled, with
    background voxels of the body only.
    """
    markers = np.zeros(bones.shape, np.int32)
    for name in skeleton.names:
        ball = _balls(bones.shape, bone_vox[name], spacing, 0.75 * hmax) & bones
        markers[ball & (markers == 0)] = skeleton.labels[name]
    box = _bbox(bones, pad=1)
    inner_mask, inner_markers = interior[box], markers[box]
    depth = ndi.distance_transform_edt(inner_mask, sampling=spacing)
    inner = watershed(-depth, markers=np.where(inner_mask, inner_markers, 0), mask=inner_mask)
    start = np.where(inner > 0, inner, inner_markers)
    reach = ndi.distance_transform_edt(start == 0, sampling=spacing)
    labels = np.zeros(bones.shape, np.int32)
    labels[box] = watershed(reach, markers=start, mask=bones[box])
    out = labels.copy()
    for name in skeleton.names:
        value = skeleton.labels[name]
        mask = labels == value
        if mask.any():
            mask = _closed(mask)
        filled = _fill_capped(mask, ~inside) & inside
        out[filled & (out == 0)] = value
    return out


def _closed(mask: np.ndarray) -> np.ndarray:
    """Morphological closing by the 3x3x3 cube (fills one-voxel notches), on a padded crop."""
    nz = np.argwhere(mask)
    lo, hi = nz.min(axis=0), nz.max(axis=0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    sub = np.pad(mask[box], 2)
    cube = np.ones((3, 3, 3), bool)
    sub = ndi.binary_erosion(ndi.binary_dilation(sub, cube), cube)[2:-2, 2:-2, 2:-2]
    out = mask.copy()
    out[box] |= sub
    return out


# ----------------------------------------------------------------------------- imports
def import_label_map(
    path: str | os.PathLike[str],
    reference: sitk.Image,
    skeleton: Skeleton,
) -> tuple[sitk.Image, list[str]]:
    """Read a label map made elsewhere (Slicer, ITK-SNAP...) onto the reference grid.

    Parameters
    ----------
    path : path-like
        NIfTI / NRRD / MHA label map whose values are the skeleton's labels (0 = background).
    reference : SimpleITK.Image
        The base-pose image; the labels are resampled onto its grid with nearest-neighbour
        interpolation when their geometry differs.
    skeleton : Skeleton
        The bones and their labels.

    Returns
    -------
    labels : SimpleITK.Image
        uint8 (uint16 for labels above 255) on the reference grid.
    messages : list of str
        What was done, for the log (resampling, from which grid to which).

    Raises
    ------
    InputError
        Naming the file: non-integer values, a value no bone claims, no overlap with the
        reference grid, or bones with no voxel.
    """
    p = Path(path)
    raw = read_image(p, what="label map", pixel_type=None)
    arr = sitk.GetArrayViewFromImage(raw)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise InputError(f"label map {p} has non-integer values; labels must be integers")
    values = np.unique(arr)
    known = set(skeleton.labels.values())
    stray = sorted(int(v) for v in values if v != 0 and int(v) not in known)
    if stray or (values < 0).any():
        raise InputError(
            f"label map {p} has values {stray or sorted(int(v) for v in values if v < 0)} that no "
            f"bone claims (bones: {', '.join(f'{n}={v}' for n, v in skeleton.labels.items())})"
        )
    labels = sitk.Cast(raw, sitk.sitkUInt16)
    messages: list[str] = []
    if not same_geometry(labels, reference):
        if not _overlaps(labels, reference):
            raise InputError(
                f"label map {p} does not overlap the reference image's grid "
                f"(label map {_describe(labels)}; reference {_describe(reference)})"
            )
        labels = sitk.Resample(
            labels, reference, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt16
        )
        messages.append(
            f"label map {p}: resampled (nearest neighbour) from {_describe(raw)} to the "
            f"reference grid {_describe(reference)}"
        )
    out = sitk.GetArrayFromImage(labels)
    counts = np.bincount(out.ravel(), minlength=max(known) + 1)
    empty = [n for n, v in skeleton.labels.items() if counts[v] == 0]
    if empty:
        raise InputError(f"label map {p}: bones {empty} have no voxel on the reference grid")
    if not out.any():
        raise InputError(f"label map {p} has no labelled voxel on the reference grid")
    dtype = np.uint8 if max(known) < 256 else np.uint16
    result = _like(out.astype(dtype), reference)
    return result, messages


def _describe(image: sitk.Image) -> str:
    g = image_geometry(image)
    return (
        f"size {g['size']}, spacing {[round(v, 4) for v in g['spacing']]}, "
        f"origin {[round(v, 3) for v in g['origin']]}, "
        f"direction {[round(v, 4) for v in g['direction']]}"
    )


def _overlaps(a: sitk.Image, b: sitk.Image) -> bool:
    """Whether the physical boxes of two grids intersect (tested on b's corners and a's voxels)."""
    size = np.asarray(b.GetSize(), dtype=float)
    corners = np.array(np.meshgrid(*[[-0.5, s - 0.5] for s in size], indexing="ij")).reshape(3, -1).T
    phys = np.array([b.TransformContinuousIndexToPhysicalPoint(tuple(c)) for c in corners])
    idx_in_a = physical_to_continuous_index(a, phys)
    lo, hi = idx_in_a.min(axis=0), idx_in_a.max(axis=0)
    asize = np.asarray(a.GetSize(), dtype=float)
    return bool(np.all(hi >= -0.5) and np.all(lo <= asize - 0.5))


# ----------------------------------------------------------------------------- helpers
def _log_otsu(values: np.ndarray) -> float:
    """Otsu threshold on ``log(I - min + eps)``, ``eps`` 1 % of the 99th-percentile range.

    The logarithm separates the dark air (noise near zero) from all tissues, including the
    darker ones (muscle in T1), which a plain Otsu threshold lumps with the air when fat and
    marrow are much brighter.  Invariant to intensity offset and scale.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    lo = float(v.min())
    eps = max(0.01 * (float(np.percentile(v, 99.0)) - lo), 1e-12)
    return float(np.exp(_otsu(np.log(v - lo + eps))) - eps + lo)


def _otsu(values: np.ndarray) -> float:
    """Otsu threshold of an array of intensities (256-bin histogram)."""
    v = np.asarray(values, dtype=float).ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return lo
    hist, edges = np.histogram(v, bins=256, range=(lo, hi))
    centers = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist).astype(float)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centers)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(edges[1:][int(np.argmax(between[:-1]))])


def _like(array: np.ndarray, reference: sitk.Image) -> sitk.Image:
    """``array`` ([z, y, x]) as an image on the grid of ``reference``."""
    out = sitk.GetImageFromArray(array)
    out.CopyInformation(reference)
    return out
