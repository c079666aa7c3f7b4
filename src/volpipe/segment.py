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

__all__ = ["BACKGROUND", "body_mask", "segment_bones", "import_label_map", "read_seeds"]

#: Seed label of points that are not bone.
BACKGROUND = "background"

_METHODS = ("graphcut", "threshold")


# ----------------------------------------------------------------------------- body mask
def body_mask(
    image: sitk.Image,
    *,
    threshold: float | None = None,
    smoothing_mm: float | None = None,
    slice_axes: Sequence[int] = (0, 1, 2),
) -> sitk.Image:
    """Mask of the body (everything inside the skin).

    Parameters
    ----------
    image : SimpleITK.Image
        3-D scalar image (any pixel type).
    threshold : float, optional
        Intensity above which a voxel is tissue; default: Otsu's threshold of the smoothed image.
    smoothing_mm : float, optional
        Standard deviation (mm) of the light Gaussian smoothing applied before thresholding;
        default: the largest voxel spacing.
    slice_axes : sequence of int
        Array axes (``[z, y, x]`` order) along which holes are also filled slice by slice, so
        that dark tissue open to the edge of the field of view (a limb cut by the scan) is
        still inside the body.  ``()`` fills 3-D holes only.

    Returns
    -------
    SimpleITK.Image
        uint8 mask (1 = body) on the grid of ``image`` (same size, spacing, origin, direction):
        the largest face-connected component above the threshold, with holes filled in 3-D and
        in every slice along ``slice_axes``.

    Raises
    ------
    InputError
        If the image is not 3-D or scalar, or if no voxel is above the threshold.
    """
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(
            f"body_mask: needs a 3-D scalar image, got {image.GetDimension()}-D with "
            f"{image.GetNumberOfComponentsPerPixel()} components"
        )
    sigma = float(max(image.GetSpacing())) if smoothing_mm is None else float(smoothing_mm)
    img = sitk.Cast(image, sitk.sitkFloat32)
    if sigma > 0:
        img = sitk.SmoothingRecursiveGaussian(img, sigma)
    arr = sitk.GetArrayFromImage(img)
    if threshold is None:
        threshold = _otsu(arr)
    tissue = arr > threshold
    if not tissue.any():
        raise InputError(f"body_mask: no voxel is above the threshold {threshold:g}")
    lab, n = ndi.label(tissue)
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        tissue = lab == int(np.argmax(sizes))
    mask = ndi.binary_fill_holes(tissue)
    for axis in slice_axes:
        if axis not in (0, 1, 2):
            raise InputError(f"body_mask: slice_axes must be array axes 0, 1 or 2, got {axis!r}")
        filled = np.empty_like(mask)
        for i in range(mask.shape[axis]):
            sl = [slice(None)] * 3
            sl[axis] = i
            filled[tuple(sl)] = ndi.binary_fill_holes(mask[tuple(sl)])
        mask |= filled
    return _like(mask.astype(np.uint8), image)


