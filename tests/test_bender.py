"""volpipe.weights on real anatomy: Bender's arm labelmap, compared with Bender's own weights.

Reads ``/work/shared/data/bender-arm`` (KitwareMedical/Bender test data) and skips when it is
absent.  The bone voxels (label 253) are split per bone by Bender's skinned map (labels 2..22,
one per armature bone; bone 0 is label 2), the body is every labelled voxel.  Bender's
``weight_00.mha`` is its heat-diffusion weight of bone 0 (-1 outside the body).

Measured (harmonic, factor 3): Pearson r = 0.987 inside the body (0.986 at factor 2, rbf 0.992);
the test asserts r >= 0.95.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import read_image
from volpipe.skeleton import Bone, Skeleton
from volpipe.weights import compute_weights, dense_weights

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "bender-arm"
FILES = ("man-arm-2mm.mha", "man-arm-2mm-skinned.mha", "weight_00.mha", "man-arm-2mm-armature.vtk")

pytestmark = pytest.mark.skipif(
    not all((DATA / f).exists() for f in FILES), reason=f"Bender arm data not found in {DATA}"
)


def _armature_parents(path: Path) -> list[int | None]:
    """Parent of every bone of a Bender armature (VTK polydata, one 2-point line per bone).

    A bone's parent is the first bone whose tail is the bone's head; the first bone is the root.
    """
    text = path.read_text()
    n_points = int(re.search(r"POINTS\s+(\d+)", text).group(1))
    body = text.split("POINTS", 1)[1].split("\n", 1)[1]
    coords = np.array(body.split("LINES", 1)[0].split(), dtype=float)[: 3 * n_points].reshape(-1, 3)
    lines = text.split("LINES", 1)[1].split("\n", 1)[1].split("CELL_DATA", 1)[0].split()
    cells = np.array(lines, dtype=int).reshape(-1, 3)[:, 1:]
    heads, tails = coords[cells[:, 0]], coords[cells[:, 1]]
    parents: list[int | None] = [None]
    for i in range(1, len(cells)):
        match = np.flatnonzero(np.linalg.norm(tails[:i] - heads[i], axis=1) < 1e-3)
        parents.append(int(match[0]) if len(match) else 0)
    return parents


def _crop(image: sitk.Image, lo: np.ndarray, hi: np.ndarray) -> sitk.Image:
    """The region [lo, hi) (z, y, x) of ``image``, keeping its physical placement."""
    return image[int(lo[2]):int(hi[2]), int(lo[1]):int(hi[1]), int(lo[0]):int(hi[0])]


def test_harmonic_weights_correlate_with_bender():
    tissue = read_image(DATA / "man-arm-2mm.mha", what="Bender arm labelmap", pixel_type=None)
    skinned = read_image(DATA / "man-arm-2mm-skinned.mha", what="Bender skinned map", pixel_type=None)
    reference = read_image(DATA / "weight_00.mha", what="Bender bone-0 weights")
    parents = _armature_parents(DATA / "man-arm-2mm-armature.vtk")
    tis = sitk.GetArrayViewFromImage(tissue)
    assign = sitk.GetArrayViewFromImage(skinned).astype(np.int64)
    bone_labels = np.where(tis == 253, assign, 0).astype(np.uint16)
    present = sorted(int(v) for v in np.unique(bone_labels) if v > 0)
    assert present == list(range(2, 2 + len(parents))), "one skinned label per armature bone"
    skeleton = Skeleton(tuple(
        Bone(f"bone{i}", 2 + i, parent=None if p is None else f"bone{p}") for i, p in enumerate(parents)
    ), source="Bender armature")

    labels = sitk.GetImageFromArray(bone_labels)
    labels.CopyInformation(tissue)
    body = sitk.Cast(tissue > 0, sitk.sitkUInt8)
    nz = np.argwhere(tis > 0)
    lo = np.maximum(nz.min(axis=0) - 2, 0)
    hi = np.minimum(nz.max(axis=0) + 3, tis.shape)
    labels, body, reference = (_crop(im, lo, hi) for im in (labels, body, reference))

    vw = compute_weights(labels, body, skeleton, method="harmonic", factor=3)
    ours = dense_weights(vw, bones=["bone0"])[..., 0]
    theirs = sitk.GetArrayFromImage(reference)
    inside = theirs >= 0
    r = float(np.corrcoef(ours[inside], theirs[inside])[0, 1])
    assert r >= 0.95, f"Pearson correlation with Bender's bone-0 weights {r:.3f}"
    # and the weights are ours, not a copy: bone-0 voxels are exactly one-hot
    assert np.all(ours[sitk.GetArrayViewFromImage(labels) == 2] == 1.0)
