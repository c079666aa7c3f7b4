"""Volume SSD by backward mapping: exactness on bones, residuals, masks, chunked/distributed paths."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
import SimpleITK as sitk
from scenes import along_axis, on_grid, smoothstep_weights

from volpipe import deform, preimage
from volpipe.io import InputError, image_geometry
from volpipe.spatial import (
    apply_matrix,
    grid_points,
    invert_rigid,
    physical_to_continuous_index,
    rigid_matrix,
    rotation_matrix,
    sitk_from_matrix,
)
from volpipe.weights import VoxelWeights, dense_weights, write_weights

SIZE = (30, 26, 22)  # x, y, z
BLEND_HALF_MM = 7.0


def _grid(size=SIZE, spacing=(0.9, 0.7, 1.2), origin=(12.0, -7.0, 4.0), angle=0.35) -> sitk.Image:
    img = sitk.Image(list(size), sitk.sitkFloat32)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(tuple(rotation_matrix([1.0, 2.0, 3.0], angle).ravel()))
    return img


def _texture(points: np.ndarray) -> np.ndarray:
    p = points
    return (100 + 30 * np.sin(0.45 * p[..., 0]) * np.cos(0.3 * p[..., 1]) + 20 * np.sin(0.5 * p[..., 2])
            + 0.8 * p[..., 0]).astype(np.float32)


class Scene:
    """Two bones ("a" then "b") along the grid's x axis, smooth blend of width 2*BLEND_HALF_MM."""

    def __init__(self, grid: sitk.Image | None = None):
        self.grid = _grid() if grid is None else grid
        pts, self.center, self.axis, self.s = along_axis(self.grid, 0)
        self.normal = np.array(self.grid.GetDirection()).reshape(3, 3)[:, 2]
        self.rest = self.image(_texture(pts))
        self.weights = smoothstep_weights(self.s, BLEND_HALF_MM, image_geometry(self.grid))
        labels = np.zeros(self.s.shape, np.uint16)
        labels[self.s < -BLEND_HALF_MM] = 1
        labels[self.s > BLEND_HALF_MM] = 2
        self.labels = self.image(labels)

    def image(self, array: np.ndarray) -> sitk.Image:
        img = sitk.GetImageFromArray(array)
        img.CopyInformation(self.grid)
        return img

    def flex(self, degrees: float, shift=(0.0, 0.0, 0.0)) -> dict[str, np.ndarray]:
        r = rotation_matrix(self.normal, np.radians(degrees))
        return {"a": np.eye(4), "b": rigid_matrix(r, np.asarray(shift), center=self.center)}


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


def _rigid_reference(image: sitk.Image, t: np.ndarray, grid: sitk.Image, interp=sitk.sitkLinear) -> np.ndarray:
    """SimpleITK resample of ``image`` moved rigidly by ``t`` (base -> pose) onto ``grid``."""
    out = sitk.Resample(image, grid, sitk_from_matrix(invert_rigid(t)), interp, 0.0, image.GetPixelID())
    return sitk.GetArrayFromImage(out)


def _deep_in(scene: Scene, t: np.ndarray, grid: sitk.Image, smin: float) -> np.ndarray:
    """Output voxels whose rigid pre-image under ``t`` has s > smin and lies 1 voxel inside the grid."""
    pts = grid_points(grid)
    pre = pts @ invert_rigid(t)[:3, :3].T + invert_rigid(t)[:3, 3]
    s = (pre - scene.center) @ scene.axis
    u = physical_to_continuous_index(scene.grid, pre)
    inside = np.all((u >= 1) & (u <= np.array(scene.grid.GetSize()) - 2), axis=-1)
    return inside & (s > smin)


@pytest.mark.parametrize("blend", deform.BLENDS)
def test_identity_transforms_give_the_rest_volume(scene, blend):
    ident = {"a": np.eye(4), "b": np.eye(4)}
    res = deform.deform_volume(scene.rest, scene.weights, ident, blend=blend, return_residual=True)
    np.testing.assert_allclose(sitk.GetArrayFromImage(res.image), sitk.GetArrayFromImage(scene.rest), atol=1e-4)
    assert np.all(sitk.GetArrayFromImage(res.valid) == 1)
    assert float(np.nanmax(res.residual_vox)) < 1e-6
    for key in ("GetOrigin", "GetSpacing", "GetDirection", "GetSize"):
        assert getattr(res.image, key)() == getattr(scene.rest, key)()


@pytest.mark.parametrize("blend", deform.BLENDS)
def test_bone_voxels_move_exactly_rigidly(scene, blend):
    tr = scene.flex(25.0, shift=(0.6, -0.4, 0.3))
    res = deform.deform_volume(scene.rest, scene.weights, tr, blend=blend)
    got = sitk.GetArrayFromImage(res.image)
    expected = _rigid_reference(scene.rest, tr["b"], scene.grid)
    deep = _deep_in(scene, tr["b"], scene.grid, BLEND_HALF_MM + 1.5)
    assert deep.sum() > 500
    assert np.all(sitk.GetArrayFromImage(res.valid)[deep] == 1)
    np.testing.assert_allclose(got[deep], expected[deep], atol=2e-3)
    # bone "a" did not move: its voxels are the rest volume
    still = (scene.s < -BLEND_HALF_MM - 1.5) & _deep_in(scene, np.eye(4), scene.grid, -np.inf)
    still &= ~_deep_in(scene, tr["b"], scene.grid, -BLEND_HALF_MM)  # not covered by moved material
    np.testing.assert_allclose(got[still], sitk.GetArrayFromImage(scene.rest)[still], atol=1e-4)


def test_residual_small_in_tissue_checked_independently(scene):
    """Deform the coordinate functions (trilinear is exact for them) to read back every pre-image x,
    then check |M(x) x - y| with an independent numpy blend of the dense weights (where x lies
    nearest a voxel of bone b, which bone priority moves rigidly out to its faces, the smaller of
    that and |T_b x - y|)."""
    tr = scene.flex(40.0)
    pts = grid_points(scene.grid)
    pre = []
    for k in range(3):
        r = deform.deform_volume(scene.image(pts[..., k].astype(np.float32)), scene.weights, tr,
                                 return_residual=True)
        pre.append(sitk.GetArrayFromImage(r.image).astype(float))
    x = np.stack(pre, -1)
    valid = sitk.GetArrayFromImage(r.valid) == 1
    u = physical_to_continuous_index(scene.grid, x)
    interior = valid & np.all((u >= 1) & (u <= np.array(SIZE) - 2), axis=-1)
    assert interior.mean() > 0.5
    dense = dense_weights(scene.weights)  # (Z, Y, X, 2)
    coords = u[interior][:, ::-1].T  # z, y, x
    w = np.stack([ndi.map_coordinates(dense[..., j], coords, order=1) for j in range(2)], -1)
    xi = x[interior]
    moved = sum(w[:, j:j + 1] * (xi @ tr[b][:3, :3].T + tr[b][:3, 3]) for j, b in enumerate("ab"))
    a_out = np.array(scene.grid.GetDirection()).reshape(3, 3) * np.array(scene.grid.GetSpacing())
    resid_vox = np.linalg.norm((moved - pts[interior]) @ np.linalg.inv(a_out).T, axis=-1)
    near = np.floor(u[interior] + 0.5).astype(int)
    near_w = dense[near[:, 2], near[:, 1], near[:, 0]]
    for j, b in enumerate("ab"):
        in_bone = near_w[:, j] == 1.0
        rigid = xi[in_bone] @ tr[b][:3, :3].T + tr[b][:3, 3] - pts[interior][in_bone]
        resid_vox[in_bone] = np.minimum(resid_vox[in_bone], np.linalg.norm(rigid @ np.linalg.inv(a_out).T, axis=-1))
    assert np.percentile(resid_vox, 99) < 0.15
    assert resid_vox.max() < 0.5
    # the kernel's own residual agrees with the independent one
    np.testing.assert_allclose(r.residual_vox[interior], resid_vox, atol=2e-3)


@pytest.mark.parametrize("method", deform.METHODS)
def test_coarse_cells_agree_with_the_voxel_by_voxel_solve(scene, method):
    """Coarse cells (pre-images interpolated inside output cells for the fixed point; cells of
    4 weight voxels scan converted, polished where the blend bends) change neither the mask nor
    the values beyond the solver's tolerance, against cells of one voxel (``coarse=1``), a voxel
    inside the grid's faces."""
    tr = scene.flex(45.0, shift=(0.4, -0.3, 0.2))
    fine = deform.deform_volume(scene.rest, scene.weights, tr, coarse=1, return_residual=True, method=method)
    fast = deform.deform_volume(scene.rest, scene.weights, tr, coarse=4, return_residual=True, method=method)
    vf, vc = (sitk.GetArrayFromImage(r.valid) == 1 for r in (fine, fast))
    inner = np.zeros(vf.shape, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    assert vf.mean() > 0.5
    assert np.mean((vf != vc)[inner]) < 0.01
    both = vf & vc
    diff = np.abs(sitk.GetArrayFromImage(fast.image) - sitk.GetArrayFromImage(fine.image))[both]
    scale = float(np.ptp(sitk.GetArrayFromImage(scene.rest)))
    assert np.percentile(diff, 99) < 0.02 * scale
    assert np.nanpercentile(fast.residual_vox[vc], 99) < 0.2
    assert np.nanmax(fast.residual_vox[vc]) <= 0.5


@pytest.mark.parametrize("method", deform.METHODS)
def test_one_compile_of_the_kernels_serves_writable_and_read_only_rest_images(scene, method):
    """A float32 image reaches the kernels as a read-only view of SimpleITK's buffer, a float64
    one as a writable copy, a label map's coordinates as broadcast views: numba types each
    kind of array apart, so each would compile the whole kernel again (30 to 40 s) unless they
    all reach it as one kind."""
    from volpipe import scan_conversion

    kernel = {"scan": scan_conversion._scan, "fixed-point": preimage._run_parallel}[method]
    tr = scene.flex(20.0)
    first = deform.deform_volume(scene.rest, scene.weights, tr, method=method)
    compiled = len(kernel.signatures)
    assert compiled >= 1
    as_float64 = deform.deform_volume(sitk.Cast(scene.rest, sitk.sitkFloat64), scene.weights, tr, method=method)
    deform.deform_labels(scene.labels, scene.weights, tr, method=method)
    assert len(kernel.signatures) == compiled
    np.testing.assert_array_equal(sitk.GetArrayFromImage(as_float64.image), sitk.GetArrayFromImage(first.image))


def test_voxels_without_pre_image_are_masked(scene):
    shift = 2.7 * scene.grid.GetSpacing()[0] * scene.axis  # 2.7 voxels along the grid's x axis
    t = rigid_matrix(np.eye(3), shift)
    res = deform.deform_volume(scene.rest, scene.weights, {"a": t, "b": t}, default=-5.0)
    valid = sitk.GetArrayFromImage(res.valid)
    assert valid.dtype == np.uint8
    assert np.all(valid[:, :, :3] == 0)
    assert np.all(valid[:, :, 3:] == 1)
    assert np.all(sitk.GetArrayFromImage(res.image)[:, :, :3] == -5.0)


def test_output_on_another_oblique_anisotropic_grid(scene):
    ref = _grid(size=(24, 20, 30), spacing=(0.6, 1.1, 0.8), origin=(14.0, -5.0, 6.0), angle=-0.5)
    t = rigid_matrix(rotation_matrix([0.2, -1.0, 0.4], 0.3), np.array([1.0, 0.5, -0.7]),
                     center=scene.center)
    res = deform.deform_volume(scene.rest, scene.weights, {"a": t, "b": t}, reference=ref)
    assert res.image.GetSize() == ref.GetSize()
    assert res.image.GetDirection() == ref.GetDirection()
    expected = _rigid_reference(scene.rest, t, ref)
    pts = grid_points(ref)
    u = physical_to_continuous_index(scene.grid, pts @ invert_rigid(t)[:3, :3].T + invert_rigid(t)[:3, 3])
    inside = np.all((u >= 0.5) & (u <= np.array(SIZE) - 1.5), axis=-1)
    outside = np.any((u < -0.6) | (u > np.array(SIZE) - 0.4), axis=-1)
    assert inside.sum() > 1000 and outside.sum() > 100
    np.testing.assert_allclose(sitk.GetArrayFromImage(res.image)[inside], expected[inside], atol=2e-3)
    valid = sitk.GetArrayFromImage(res.valid)
    assert np.all(valid[inside] == 1) and np.all(valid[outside] == 0)


def test_dq_and_linear_agree_for_small_rotations(scene):
    tr = scene.flex(3.0)
    lin = deform.deform_volume(scene.rest, scene.weights, tr, blend="linear")
    dq = deform.deform_volume(scene.rest, scene.weights, tr, blend="dq")
    both = (sitk.GetArrayFromImage(lin.valid) == 1) & (sitk.GetArrayFromImage(dq.valid) == 1)
    a, b = sitk.GetArrayFromImage(lin.image)[both], sitk.GetArrayFromImage(dq.image)[both]
    span = float(np.ptp(sitk.GetArrayFromImage(scene.rest)))
    assert np.max(np.abs(a - b)) < 0.01 * span
    # and they differ for a large rotation in the blend zone (dq keeps volume, linear shrinks)
    big_l = sitk.GetArrayFromImage(deform.deform_volume(scene.rest, scene.weights, scene.flex(70.0)).image)
    big_d = sitk.GetArrayFromImage(deform.deform_volume(scene.rest, scene.weights, scene.flex(70.0), blend="dq").image)
    assert np.max(np.abs(big_l - big_d)) > 0.05 * span


def test_labels_follow_the_same_mapping(scene):
    tr = scene.flex(30.0)
    moved = deform.deform_labels(scene.labels, scene.weights, tr)
    assert moved.GetPixelID() == scene.labels.GetPixelID()
    got = sitk.GetArrayFromImage(moved)
    expected = _rigid_reference(scene.labels, tr["b"], scene.grid, sitk.sitkNearestNeighbor)
    deep = _deep_in(scene, tr["b"], scene.grid, BLEND_HALF_MM + 1.5)
    assert np.all(got[deep] == 2)
    np.testing.assert_array_equal(got[deep], expected[deep])
    assert set(np.unique(got).tolist()) <= {0, 1, 2}


def test_scan_moves_labels_in_one_pass_with_the_pre_images_of_its_samples(scene):
    """The scan conversion keeps the pre-images that its samples used and votes the labels from
    them in one pass; moving the rest index coordinates as volumes (three passes, as the fixed
    point does) finds the same pre-images, so the same labels."""
    tr = scene.flex(30.0)
    grid = deform._grid_of(scene.labels)
    options = dict(blend="linear", iterations=12, tolerance=0.05, max_residual=0.5, segment=64, coarse=4,
                   bone_priority=True, body=None, method="scan", default=0.0, weight_interpolation="linear",
                   want_residual=False)

    def three_passes(values, nearest, want_pre):
        image, status, _, _ = deform._deform_array(values, grid, scene.weights, tr, grid, nearest_sample=nearest,
                                                   **options)
        return image, status, None

    arr = sitk.GetArrayViewFromImage(scene.labels)
    for interpolation in ("distance", "linear"):
        expected = sitk.GetArrayFromImage(deform._move_labels(scene.labels, arr, three_passes, None, interpolation))
        got = sitk.GetArrayFromImage(deform.deform_labels(scene.labels, scene.weights, tr, method="scan",
                                                          interpolation=interpolation))
        assert {1, 2} <= set(np.unique(got).tolist())
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("method", ["scan", "fixed-point"])
def test_labels_moved_with_the_volume_are_those_moved_alone(scene, method, monkeypatch):
    """``deform_volume(labels=...)`` reads the labels at the volume's own pre-images: the label map
    of ``deform_labels`` with the same options, for each resampling rule, beside the volume of a
    call without labels, and the scan conversion makes one pass for both; the baseline's
    ``piecewise_rigid(labels=...)`` is ``piecewise_rigid_labels``'."""
    tr = scene.flex(35.0, shift=(0.4, -0.3, 0.2))
    body = scene.image((np.abs(scene.s) < 11.0).astype(np.uint8))
    out = _grid(size=(28, 24, 21), spacing=(0.8, 0.75, 1.1), origin=(12.4, -6.6, 4.3), angle=0.3)
    alone = deform.deform_volume(scene.rest, scene.weights, tr, reference=out, body=body, method=method)
    passes = []
    real = deform._deform_array
    monkeypatch.setattr(deform, "_deform_array", lambda *a, **k: passes.append(1) or real(*a, **k))
    for interpolation in deform.LABEL_INTERPOLATIONS:
        passes.clear()
        both = deform.deform_volume(scene.rest, scene.weights, tr, reference=out, body=body, method=method,
                                    labels=scene.labels, label_interpolation=interpolation)
        if method == "scan":
            assert len(passes) == 1
        expected = sitk.GetArrayFromImage(deform.deform_labels(scene.labels, scene.weights, tr, reference=out,
                                                               body=body, method=method, interpolation=interpolation))
        got = sitk.GetArrayFromImage(both.labels)
        assert {1, 2} <= set(np.unique(got).tolist())
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(sitk.GetArrayFromImage(both.image), sitk.GetArrayFromImage(alone.image))
        np.testing.assert_array_equal(sitk.GetArrayFromImage(both.valid), sitk.GetArrayFromImage(alone.valid))
        baseline = deform.piecewise_rigid(scene.rest, scene.weights, tr, reference=out, body=body,
                                          labels=scene.labels, label_interpolation=interpolation)
        expected = deform.piecewise_rigid_labels(scene.labels, scene.weights, tr, reference=out, body=body,
                                                 interpolation=interpolation)
        np.testing.assert_array_equal(sitk.GetArrayFromImage(baseline.labels), sitk.GetArrayFromImage(expected))
    elsewhere = sitk.Image([n - 1 for n in scene.labels.GetSize()], sitk.sitkUInt16)
    elsewhere.CopyInformation(_grid(size=elsewhere.GetSize()))
    for run in (deform.deform_volume, deform.piecewise_rigid):
        with pytest.raises(InputError, match="not on the rest grid"):
            run(scene.rest, scene.weights, tr, labels=elsewhere)
        with pytest.raises(InputError, match="interpolation"):
            run(scene.rest, scene.weights, tr, labels=scene.labels, label_interpolation="cubic")


@pytest.mark.parametrize(("interpolation", "reference"), [("linear", sitk.sitkLabelLinear),
                                                         ("nearest", sitk.sitkNearestNeighbor)])
def test_labels_moved_rigidly_match_simpleitk(scene, interpolation, reference):
    """Under one rigid motion the label mapping is SimpleITK's resampling of the label map with the
    same interpolator: label-linear (the label of largest trilinear weight) or nearest."""
    t = rigid_matrix(rotation_matrix(scene.normal, np.radians(9.0)), np.array([0.37, -0.21, 0.29]),
                     center=scene.center)
    moved = deform.deform_labels(scene.labels, scene.weights, {"a": t, "b": t}, interpolation=interpolation)
    got = sitk.GetArrayFromImage(moved)
    expected = _rigid_reference(scene.labels, t, scene.grid, reference)
    inside = got > 0
    assert inside.mean() > 0.3
    assert np.mean(got[inside] == expected[inside]) > 0.995
    if interpolation == "linear":  # both boundaries are planes: exact under linear, not nearest
        nearest = sitk.GetArrayFromImage(deform.deform_labels(scene.labels, scene.weights, {"a": t, "b": t},
                                                              interpolation="nearest"))
        assert np.mean(got[inside] == expected[inside]) >= np.mean(nearest[inside] == expected[inside])


def _two_ellipsoids(motion: np.ndarray | None = None) -> sitk.Image:
    """Two touching ellipsoids (labels 1, a thin one, and 2) on an anisotropic oblique grid,
    voxelised at the voxel centres after ``motion`` (4 x 4, LPS mm; none: at rest)."""
    grid = _grid(size=(34, 30, 24), spacing=(0.9, 0.8, 1.3), angle=0.2)
    points = grid_points(grid).reshape(-1, 3)
    if motion is not None:  # the rest point of each posed voxel centre
        points = apply_matrix(np.linalg.inv(motion), points)
    centre = np.asarray(grid.TransformContinuousIndexToPhysicalPoint((17.0, 15.0, 12.0)))
    thin = np.sum(((points - centre) / np.array([6.0, 2.0, 2.4])) ** 2, axis=1) <= 1.0
    round_ = np.sum(((points - centre - np.array([0.0, 4.5, 0.0])) / np.array([4.5, 3.5, 3.0])) ** 2, axis=1) <= 1.0
    labels = np.where(thin, 1, np.where(round_, 2, 0)).astype(np.uint16)
    image = sitk.GetImageFromArray(labels.reshape(sitk.GetArrayViewFromImage(grid).shape))
    image.CopyInformation(grid)
    return image


def _dice_after_motions(voxelise, centre_index: tuple[float, float, float], bone_labels: dict[str, int], *,
                        values: tuple[int, ...], motions: int, seed: int, max_deg: float) -> dict[str, np.ndarray]:
    """Dice of each label of ``values`` between ``voxelise(None)`` moved by the baseline (every
    bone of ``bone_labels`` by the same seeded rigid motion about the grid point ``centre_index``)
    and ``voxelise(motion)``, the shape voxelised after the motion: (motions, len(values)) per
    label interpolation, ``"distance"`` and ``"linear"``."""
    rest = voxelise(None)
    centre = np.asarray(rest.TransformContinuousIndexToPhysicalPoint(centre_index))
    rng = np.random.default_rng(seed)
    dice: dict[str, list] = {"distance": [], "linear": []}
    for _ in range(motions):
        axis = rng.normal(size=3)
        motion = rigid_matrix(rotation_matrix(axis / np.linalg.norm(axis), np.radians(rng.uniform(5.0, max_deg))),
                              rng.uniform(-1.0, 1.0, 3), center=centre)
        truth = sitk.GetArrayFromImage(voxelise(motion))
        for interpolation, figures in dice.items():
            moved = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(
                rest, rest, dict.fromkeys(bone_labels, motion), bone_labels=bone_labels,
                interpolation=interpolation))
            figures.append([2 * np.sum((moved == v) & (truth == v)) / (np.sum(moved == v) + np.sum(truth == v))
                            for v in values])
    return {k: np.array(v) for k, v in dice.items()}


def test_distance_labels_follow_a_moved_smooth_shape_closer_than_the_vote():
    """Rigid motions of two voxelised ellipsoids (one 4 voxels thin) against the ellipsoids
    voxelised after the motion: the signed-distance choice beats the trilinear vote on average
    (by 0.008 in Dice when written) and never loses by more than a few voxels."""
    dice = _dice_after_motions(_two_ellipsoids, (17.0, 15.0, 12.0), {"a": 1, "b": 2}, values=(1, 2), motions=6,
                               seed=3, max_deg=40.0)
    distance, vote = dice["distance"], dice["linear"]
    assert distance.mean() > vote.mean() + 0.006
    assert np.all(distance > vote - 0.02)
    assert distance.min() > 0.85


def _shell(motion: np.ndarray | None = None) -> sitk.Image:
    """A shell one voxel thick (label 1) around a core (label 2), voxelised at the voxel centres
    after ``motion``."""
    grid = _grid(size=(40, 40, 30), spacing=(1.0, 1.0, 1.2), angle=0.0)
    points = grid_points(grid).reshape(-1, 3)
    if motion is not None:
        points = apply_matrix(np.linalg.inv(motion), points)
    centre = np.asarray(grid.TransformContinuousIndexToPhysicalPoint((20.0, 20.0, 15.0)))
    r = np.linalg.norm((points - centre) / np.array([1.0, 0.8, 0.9]), axis=1)
    labels = np.where((r >= 9.0) & (r < 10.0), 1, np.where(r < 9.0, 2, 0)).astype(np.uint8)
    image = sitk.GetImageFromArray(labels.reshape(30, 40, 40))
    image.CopyInformation(grid)
    return image


def test_the_default_vote_keeps_a_layer_one_voxel_thin_better_than_the_distance():
    """Why ``deform_labels`` votes by default and the workflow moves only bones by distance: a
    layer one voxel thin between two labels, moved rigidly, is kept better by the trilinear vote
    (Dice 0.79 against 0.75 when written)."""
    dice = _dice_after_motions(_shell, (20.0, 20.0, 15.0), {"a": 2}, values=(1,), motions=4, seed=0, max_deg=30.0)
    assert dice["linear"].mean() > dice["distance"].mean() + 0.02
    assert deform.BONE_LABEL_INTERPOLATION == "distance"
    rest = _shell()
    motion = rigid_matrix(np.eye(3), np.array([0.4, -0.3, 0.5]))
    default = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(rest, rest, {"a": motion}, bone_labels={"a": 2}))
    voted = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(rest, rest, {"a": motion}, bone_labels={"a": 2},
                                                                 interpolation="linear"))
    distance = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(rest, rest, {"a": motion}, bone_labels={"a": 2},
                                                                    interpolation="distance"))
    np.testing.assert_array_equal(default, voted)
    assert np.any(default != distance)  # so that the default's check can tell the two apart


def test_distance_labels_open_no_gap_between_two_labels_that_touch():
    """Two labels that share a face (an oblique plane through a block, 0 around it) moved rigidly
    by a fraction of a voxel: every output voxel whose 8 rest voxels are all in the block keeps
    one of the two labels (0 is chosen only where 0 is among the 8), and the plane moves with
    the block."""
    grid = _grid(size=(24, 22, 20), spacing=(0.9, 0.8, 1.3), angle=0.2)
    index = np.stack(np.meshgrid(*(np.arange(n) for n in (20, 22, 24)), indexing="ij"), axis=-1)  # z, y, x
    block = np.all((index >= 3) & (index <= np.array([16, 18, 20])), axis=-1)
    side = index @ np.array([0.5, 0.9, 1.1]) > np.array([10.0, 11.0, 12.0]) @ np.array([0.5, 0.9, 1.1])
    labels = sitk.GetImageFromArray(np.where(block, np.where(side, 2, 1), 0).astype(np.uint8))
    labels.CopyInformation(grid)
    centre = np.asarray(grid.TransformContinuousIndexToPhysicalPoint((12.0, 11.0, 10.0)))
    motion = rigid_matrix(rotation_matrix(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]),
                                          np.radians(7.0)), np.array([0.31, -0.23, 0.17]), center=centre)
    moved = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(labels, labels, {"a": motion, "b": motion},
                                                                 bone_labels={"a": 1, "b": 2}))
    # the rest index of each output voxel's pre-image
    u = physical_to_continuous_index(grid, apply_matrix(np.linalg.inv(motion), grid_points(grid).reshape(-1, 3)))
    u = u.reshape(*moved.shape, 3)[..., ::-1]  # z, y, x
    within = np.all((np.floor(u) >= 3) & (np.floor(u) + 1 <= np.array([16, 18, 20])), axis=-1)
    assert within.sum() > 2000
    assert np.all(moved[within] > 0)
    # the plane moved with the block: the label follows the side of the pre-image, but within a
    # voxel of the plane
    plane = u @ np.array([0.5, 0.9, 1.1]) - np.array([10.0, 11.0, 12.0]) @ np.array([0.5, 0.9, 1.1])
    clear = within & (np.abs(plane) > 1.5)
    np.testing.assert_array_equal(moved[clear], np.where(plane[clear] > 0, 2, 1))


def test_signed_distance_is_half_a_spacing_across_a_face():
    inside = np.zeros((5, 6, 7), bool)
    inside[1:4, 2:5, 2:6] = True
    spacing = (0.5, 0.8, 0.9)  # z, y, x
    sd = deform.signed_distance_mm(inside, spacing)
    assert sd[0, 3, 3] == pytest.approx(0.25) and sd[1, 3, 3] == pytest.approx(-0.25)  # across z
    assert sd[2, 3, 1] == pytest.approx(0.45) and sd[2, 3, 2] == pytest.approx(-0.45)  # across x
    assert sd[2, 2, 3] == pytest.approx(-0.4)  # inside: the nearest voxel outside is across y
    assert np.all(sd[inside] < 0) and np.all(sd[~inside] > 0)
    with pytest.raises(InputError, match="inside and outside"):
        deform.signed_distance_mm(np.ones((3, 3, 3), bool), spacing)


def test_piecewise_rigid_labels(scene):
    tr = scene.flex(30.0)
    moved = sitk.GetArrayFromImage(deform.piecewise_rigid_labels(scene.labels, scene.labels, tr,
                                                                 bone_labels={"a": 1, "b": 2}))
    expected = _rigid_reference(scene.labels, tr["b"], scene.grid, sitk.sitkLabelLinear)
    deep = _deep_in(scene, tr["b"], scene.grid, BLEND_HALF_MM + 1.5)
    np.testing.assert_array_equal(moved[deep], expected[deep])
    with pytest.raises(InputError, match="interpolation"):
        deform.deform_labels(scene.labels, scene.weights, tr, interpolation="cubic")
    negative = sitk.Cast(scene.labels, sitk.sitkInt16) - 1
    with pytest.raises(InputError, match="from 0"):
        deform.deform_labels(negative, scene.weights, tr)


def test_piecewise_rigid_baseline(scene):
    tr = scene.flex(30.0)
    res = deform.piecewise_rigid(scene.rest, scene.labels, tr, bone_labels={"a": 1, "b": 2})
    got = sitk.GetArrayFromImage(res.image)
    expected = _rigid_reference(scene.rest, tr["b"], scene.grid)
    # output voxels reached only by material nearer to bone b than to bone a (a stays at s < 0)
    near_b = _deep_in(scene, tr["b"], scene.grid, 1.0) & (scene.s > 1.0)
    np.testing.assert_allclose(got[near_b], expected[near_b], atol=2e-3)
    from_weights = deform.piecewise_rigid(scene.rest, scene.weights, tr)
    np.testing.assert_allclose(sitk.GetArrayFromImage(from_weights.image)[near_b], expected[near_b], atol=2e-3)
    with pytest.raises(InputError, match="bone_labels"):
        deform.piecewise_rigid(scene.rest, scene.labels, tr)


def _piecewise_by_hand(rest: sitk.Image, bone: np.ndarray, solid: np.ndarray, body: np.ndarray, mats: list[np.ndarray],
                       out: sitk.Image, max_residual: float, reach: int) -> tuple[np.ndarray, np.ndarray]:
    """The piecewise-rigid baseline voxel by voxel: every bone's candidate T_j^-1 y that falls
    within ``reach`` voxels of the box of the bone's voxels; ranked by (0: a bone voxel of its
    own bone, 1: soft tissue of its own bone (h, the bone of the rest voxel nearest x, is j) in
    the body, 2: in the air, 3: another's), then by the residual |T_h x - y| in output voxels,
    the first bone on a tie, kept up to max_residual; trilinear sampling (clamped) at it."""
    arr = sitk.GetArrayFromImage(rest).astype(np.float64)
    n = np.array(rest.GetSize(), float)
    out_to_index = np.linalg.inv(np.array(out.GetDirection()).reshape(3, 3) * np.array(out.GetSpacing()))
    image = np.zeros(sitk.GetArrayViewFromImage(out).shape, np.float32)
    valid = np.zeros(image.shape, np.uint8)
    own = [np.argwhere(bone == j)[:, ::-1] for j in range(len(mats))]  # each bone's voxels, x, y, z
    for z, y, x in np.ndindex(*image.shape):
        yp = np.array(out.TransformContinuousIndexToPhysicalPoint((float(x), float(y), float(z))))
        best, where = (4, np.inf), None
        for j, t in enumerate(mats):
            xp = invert_rigid(t)[:3, :3] @ yp + invert_rigid(t)[:3, 3]
            u = np.array(rest.TransformPhysicalPointToContinuousIndex(tuple(xp)))
            if (np.any(u < -0.5) or np.any(u > n - 0.5) or np.any(u < own[j].min(axis=0) - reach - 0.5)
                    or np.any(u > own[j].max(axis=0) + reach + 0.5)):
                continue
            i = np.clip(np.floor(u + 0.5), 0, n - 1).astype(int)
            h = bone[i[2], i[1], i[0]]
            if h == j:
                key = (0 if solid[i[2], i[1], i[0]] else (1 if body[i[2], i[1], i[0]] else 2), 0.0)
            else:
                key = (3, float(np.linalg.norm(out_to_index @ (mats[h][:3, :3] @ xp + mats[h][:3, 3] - yp))))
            if key < best:
                best, where = key, np.clip(u, 0, n - 1)
        if where is not None and best[1] <= max_residual:
            valid[z, y, x] = 1
            image[z, y, x] = ndi.map_coordinates(arr, where[::-1, None], order=1, mode="nearest")[0]
    return image, valid


def test_piecewise_rigid_baseline_keeps_bone_in_folds_and_the_smallest_residual_elsewhere(monkeypatch):
    """Three bones on an oblique, anisotropic grid, with soft tissue blended across the two
    joints and air around it, flexed there and shifted, onto another grid: every output voxel
    matches the voxel-by-voxel definition (folds, tears and approximate pre-images included),
    with and without the body mask, with the default reach and with a reach of one voxel."""
    grid = _grid(size=(12, 9, 7))
    out = _grid(size=(13, 10, 8), spacing=(0.8, 0.75, 1.1), origin=(11.0, -6.5, 4.5), angle=0.2)
    pts = grid_points(grid)
    s = pts @ np.array(grid.GetDirection()).reshape(3, 3)[:, 0]
    s = s - s.mean()
    # bone 0 below s = -2 mm, 1 up to 2.5 mm, 2 beyond, blended linearly within 1.5 mm of each cut
    lower = np.where(s < 0.25, 0, 1)  # the lower of the two bones weighted at a voxel
    w_next = np.clip(np.where(lower == 0, (s + 3.5) / 3.0, (s - 1.0) / 3.0), 0.0, 1.0)  # the upper one's weight
    idx = np.stack([lower, lower + 1], axis=-1)
    w = np.stack([1 - w_next, w_next], axis=-1).astype(np.float32)
    first = np.argmax(w, axis=-1)[..., None]
    bone = np.take_along_axis(idx, first, axis=-1)[..., 0]
    solid = np.take_along_axis(w, first, axis=-1)[..., 0] >= 1.0
    assert 0.2 < solid.mean() < 0.9 and set(np.unique(bone)) == {0, 1, 2}
    weights = VoxelWeights(idx.astype(np.uint8), w, ["a", "b", "c"], image_geometry(grid), method="test")
    rest = sitk.GetImageFromArray(_texture(pts))
    rest.CopyInformation(grid)
    t = pts @ np.array(grid.GetDirection()).reshape(3, 3)[:, 1]
    body = np.abs(t - t.mean()) < 2.0  # a slab of tissue, air on both sides
    assert 0.3 < body.mean() < 0.9
    body_image = sitk.GetImageFromArray(body.astype(np.uint8))
    body_image.CopyInformation(grid)
    c = pts.reshape(-1, 3).mean(axis=0)
    normal = np.array(grid.GetDirection()).reshape(3, 3)[:, 2]
    mats = [np.eye(4), rigid_matrix(rotation_matrix(normal, 0.5), c - rotation_matrix(normal, 0.5) @ c),
            rigid_matrix(rotation_matrix(normal, -0.4), c - rotation_matrix(normal, -0.4) @ c + [0.4, -0.3, 0.2])]
    tr = dict(zip("abc", mats, strict=True))
    for reach, max_residual, mask in ((deform._RIGID_REACH, 0.5, True), (deform._RIGID_REACH, 1.5, False),
                                      (1, 1.5, True)):
        monkeypatch.setattr(deform, "_RIGID_REACH", reach)
        res = deform.piecewise_rigid(rest, weights, tr, reference=out, max_residual=max_residual,
                                     body=body_image if mask else None)
        expected, valid = _piecewise_by_hand(rest, bone, solid, body if mask else np.ones_like(body), mats, out,
                                             max_residual, reach)
        got_valid = sitk.GetArrayFromImage(res.valid)
        assert 0.2 < valid.mean() < 1.0  # some voxels are torn, most are not
        np.testing.assert_array_equal(got_valid, valid)
        np.testing.assert_allclose(sitk.GetArrayFromImage(res.image)[valid == 1], expected[valid == 1], atol=1e-3)
    with pytest.raises(InputError, match="max_residual"):
        deform.piecewise_rigid(rest, weights, tr, max_residual=0.0)


def test_body_mask_read_on_another_grid_is_its_nearest_voxel():
    """The baseline's body mask on a grid other than the hard assignment's: a grid one voxel
    further along x and three times as fine along y reads the mask's voxel nearest each centre,
    and air beyond the mask's grid."""
    a = _grid(size=(6, 5, 4))
    body = (np.random.default_rng(0).random((4, 5, 6)) > 0.5).astype(np.uint8)
    d = np.array(a.GetDirection()).reshape(3, 3) * np.array(a.GetSpacing())
    b = _grid(size=(6, 14, 4), spacing=(0.9, 0.7 / 3, 1.2), origin=tuple(np.array(a.GetOrigin()) + d[:, 0]))
    got = deform._body_on(body, deform._grid_of(a), deform._grid_of(b))
    rows = np.floor(np.arange(14) / 3 + 0.5).astype(int)  # 13 / 3 = 4.33: still the last row
    np.testing.assert_array_equal(got[:, :, :5], body[:, rows, 1:] != 0)
    assert not got[:, :, 5].any()  # a voxel beyond the mask's grid: air
    np.testing.assert_array_equal(deform._body_on(body, deform._grid_of(a), deform._grid_of(a)), body != 0)


def test_bad_inputs_raise_clear_errors(scene):
    with pytest.raises(InputError, match=r"lack bone\(s\) \['b'\]"):
        deform.deform_volume(scene.rest, scene.weights, {"a": np.eye(4)})
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(InputError, match="bone 'b'.*not rigid"):
        deform.deform_volume(scene.rest, scene.weights, {"a": np.eye(4), "b": shear})
    with pytest.raises(InputError, match="blend"):
        deform.deform_volume(scene.rest, scene.weights, scene.flex(1.0), blend="cubic")
    with pytest.raises(InputError, match="4x4"):
        deform.deform_volume(scene.rest, scene.weights, {"a": np.eye(4), "b": np.eye(3)})


# ----------------------------------------------------------------------------- chunked path
@pytest.fixture(scope="module")
def stores(scene, tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("stores")
    rest = deform.write_volume_zarr(scene.rest, d / "rest.zarr", chunks=16)
    weights = write_weights(scene.weights, d / "weights.zarr", chunks=16)
    return rest, weights


def test_volume_zarr_round_trip_and_ome_metadata(scene, stores):
    back = deform.read_volume_zarr(stores[0])
    np.testing.assert_array_equal(sitk.GetArrayFromImage(back), sitk.GetArrayFromImage(scene.rest))
    assert back.GetDirection() == pytest.approx(scene.rest.GetDirection())
    import zarr

    ome = zarr.open_group(store=str(stores[0]), mode="r").attrs["ome"]
    assert ome["version"] == "0.5"
    scale = ome["multiscales"][0]["datasets"][0]["coordinateTransformations"][0]
    assert scale == {"type": "scale", "scale": list(scene.rest.GetSpacing())[::-1]}


@pytest.mark.parametrize("blend", deform.BLENDS)
def test_chunked_output_equals_in_memory(scene, stores, tmp_path, blend):
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr, blend=blend, segment=16, method="fixed-point")
    out = deform.deform_chunked(*stores, tr, tmp_path / "out.zarr", chunks=16, blend=blend,
                                nifti=tmp_path / "out.nii.gz", method="fixed-point")
    img = deform.read_volume_zarr(out)
    valid = deform.read_volume_zarr(out, array="labels/valid/0")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(valid), sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), sitk.GetArrayFromImage(mem.image), atol=1e-5)
    nii = sitk.ReadImage(str(tmp_path / "out.nii.gz"))
    np.testing.assert_allclose(sitk.GetArrayFromImage(nii), sitk.GetArrayFromImage(mem.image), atol=1e-5)
    assert np.allclose(nii.GetDirection(), scene.rest.GetDirection(), atol=1e-6)


@pytest.mark.parametrize("blend", deform.BLENDS)
def test_chunked_scan_conversion_equals_in_memory(scene, tmp_path, blend, monkeypatch):
    # each block scan converts only the cells that can reach it (with their neighbours): a cell
    # its bound missed would leave voxels without a pre-image (or with another one, in a fold);
    # the block computes in the whole grids' indices, so the result is the in-memory one bit for bit
    rest = deform.write_volume_zarr(scene.rest, tmp_path / "rest.zarr", chunks=8)
    weights = write_weights(scene.weights, tmp_path / "weights.zarr", chunks=8)
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr, blend=blend)
    reads = []
    real = deform._scan_tiles
    monkeypatch.setattr(deform, "_scan_tiles", lambda *a: reads.append(int(a[5].sum())) or real(*a))  # cells scanned
    out = deform.deform_chunked(rest, weights, tr, tmp_path / "out.zarr", chunks=8, blend=blend)
    blocks = np.prod([-(-n // 8) for n in scene.rest.GetSize()])
    cells = np.prod(deform._scan_cell_counts(scene.rest.GetSize()[::-1], 4))
    assert 0 < len(reads) <= blocks
    assert np.mean(reads) < cells / 2  # each block scan converts a part of the grid
    valid = sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0"))
    np.testing.assert_array_equal(valid, sitk.GetArrayFromImage(mem.valid))
    assert 0.3 < valid.mean() < 1.0
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                                  sitk.GetArrayFromImage(mem.image))  # the same arithmetic, block by block


def test_chunk_edges_per_method():
    # the scan's blocks default to 128 voxels and read tiles of at most 64, a multiple of coarse;
    # the fixed point's tiles are its chunks, which are its warm-start segments
    assert deform.chunk_edges() == (128, 64)
    assert deform.chunk_edges("fixed-point") == (64, 64)
    assert deform.chunk_edges("fixed-point", chunks=128) == (128, 128)
    assert deform.chunk_edges(chunks=32) == (32, 32)
    assert deform.chunk_edges(chunks=96, coarse=6) == (96, 60)
    assert deform.chunk_edges(chunks=256, coarse=0) == (256, 64)
    with pytest.raises(InputError, match="multiple of coarse=4"):
        deform.chunk_edges(chunks=30)
    with pytest.raises(InputError, match="positive integer"):
        deform.chunk_edges(chunks=0)
    with pytest.raises(InputError, match="method must be one of"):
        deform.chunk_edges("newton")


def test_chunked_scan_conversion_in_tiles_smaller_than_its_chunks_equals_in_memory(scene, tmp_path, monkeypatch):
    # blocks of 16 voxels reading tiles of 8 (as the default blocks of 128 read tiles of 64): the
    # same cells, read from more tiles, so the in-memory result bit for bit; without chunks the
    # output store has the method's default chunks
    monkeypatch.setattr(deform, "_SCAN_TILE", 8)
    assert deform.chunk_edges(chunks=16) == (16, 8)
    rest = deform.write_volume_zarr(scene.rest, tmp_path / "rest.zarr", chunks=8)
    weights = write_weights(scene.weights, tmp_path / "weights.zarr", chunks=8)
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr)
    tiles = []
    real = deform._TILES.acquire
    monkeypatch.setattr(deform._TILES, "acquire", lambda run, t, source: tiles.append(source.tile) or real(run, t, source))
    import zarr

    for chunks in (16, None):
        out = deform.deform_chunked(rest, weights, tr, tmp_path / f"out{chunks}.zarr", chunks=chunks)
        assert zarr.open_group(store=str(out), mode="r")["0"].chunks == (chunks or 128,) * 3
        np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                      sitk.GetArrayFromImage(mem.valid))
        np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                                      sitk.GetArrayFromImage(mem.image))
    assert tiles and set(tiles) == {8}


def test_chunked_scan_conversion_off_a_shared_grid_equals_in_memory(scene, tmp_path):
    # weights on a coarser grid than the rest image: each block reads the rest box under its cells
    coarse = Scene(_grid(size=(20, 18, 16), spacing=(1.3, 1.0, 1.6)))
    rest = deform.write_volume_zarr(scene.rest, tmp_path / "rest.zarr", chunks=8)
    weights = write_weights(coarse.weights, tmp_path / "weights.zarr", chunks=8)
    tr = coarse.flex(30.0)
    mem = deform.deform_volume(scene.rest, coarse.weights, tr)
    out = deform.deform_chunked(rest, weights, tr, tmp_path / "out.zarr", chunks=8)
    valid = sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0"))
    np.testing.assert_array_equal(valid, sitk.GetArrayFromImage(mem.valid))
    assert 0.3 < valid.mean() < 1.0
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                                  sitk.GetArrayFromImage(mem.image))


def test_chunked_scan_conversion_with_a_body_and_a_small_pool_equals_in_memory(tmp_path, monkeypatch):
    # the fold (body priority, air cells) block by block; with a pool of 20 tiles the blocks that
    # need more are halved across their rows
    fold = FoldScene()
    rest = deform.write_volume_zarr(fold.rest, tmp_path / "rest.zarr", chunks=8, body=fold.body)
    weights = write_weights(fold.weights, tmp_path / "weights.zarr", chunks=8)
    mem = deform.deform_volume(fold.rest, fold.weights, fold.transforms, body=fold.body)
    regions = []
    real = deform._scan_region
    tile_bytes = 8 ** 3 * (4 * 2 + 2 + 4 + 1)  # weights and indices of 2 bones, rest, body (no one-hot codes)
    monkeypatch.setattr(deform, "_TILES", deform._TilePool(20 * tile_bytes))
    monkeypatch.setattr(deform, "_scan_region", lambda c, a, b: regions.append((a, b)) or real(c, a, b))
    out = deform.deform_chunked(rest, weights, fold.transforms, tmp_path / "out.zarr", chunks=8)
    blocks = np.prod([-(-n // 8) for n in fold.rest.GetSize()])
    assert len(regions) > blocks  # some blocks were halved
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                                  sitk.GetArrayFromImage(mem.image))  # the same arithmetic, block by block
    where, expected = fold.folded_body()
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out))[where], expected[where],
                               atol=1e-3)


def test_chunked_output_equals_in_memory_when_every_voxel_is_solved(scene, stores, tmp_path):
    # coarse=1: the kernel reads per-voxel blend matrices, which the tile pool builds with each tile
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr, segment=16, coarse=1, method="fixed-point")
    out = deform.deform_chunked(*stores, tr, tmp_path / "out.zarr", chunks=16, coarse=1, method="fixed-point")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                               sitk.GetArrayFromImage(mem.image), atol=1e-5)


def test_chunked_blocks_split_under_a_memory_budget_equal_in_memory(scene, stores, tmp_path, monkeypatch):
    # with a tile pool that holds no tile every block is halved down to single coarse-cell rows,
    # each read with its own (smaller) tile set and run alone; node rows keep their warm-start
    # chains, so nothing changes
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr, segment=16, method="fixed-point")
    regions = []
    real = deform._deform_region
    monkeypatch.setattr(deform, "_TILES", deform._TilePool(0))
    monkeypatch.setattr(deform, "_deform_region", lambda c, a, b: regions.append((a, b)) or real(c, a, b))
    out = deform.deform_chunked(*stores, tr, tmp_path / "out.zarr", chunks=16, method="fixed-point")
    blocks = np.prod([-(-n // 16) for n in scene.rest.GetSize()])
    assert len(regions) > 4 * blocks
    assert any(b[0] - a[0] <= 4 and b[1] - a[1] <= 4 for a, b in regions)  # down to one cell row
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                               sitk.GetArrayFromImage(mem.image), atol=1e-5)
    assert deform._TILES.held == 0  # the run's end emptied the pool


def _resident() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_chunked_blocks_read_the_tiles_their_misses_name(scene, stores, tmp_path, monkeypatch):
    # every block starts from its own tile only and its margin never grows: each further tile comes
    # from a miss that names it, and the result still equals the in-memory one
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    mem = deform.deform_volume(scene.rest, scene.weights, tr, segment=16, method="fixed-point")

    def own_tile(corners_phys, mats, lo, hi, presence, grid, tile, pad):
        u = corners_phys @ grid.to_index[:3, :3].T + grid.to_index[:3, 3]
        return (np.clip(np.floor(u.min(axis=0)), 0, None).astype(np.int64) // tile)[None, ::-1]

    counts = []
    real = deform._deform_tiles
    monkeypatch.setattr(deform, "_block_tiles", own_tile)
    monkeypatch.setattr(deform, "_MAX_GROW", 1)
    monkeypatch.setattr(deform, "_deform_tiles", lambda c, a, b, t, r: counts.append(len(t)) or real(c, a, b, t, r))
    out = deform.deform_chunked(*stores, tr, tmp_path / "out.zarr", chunks=16, method="fixed-point")
    blocks = np.prod([-(-n // 16) for n in scene.rest.GetSize()])
    assert len(counts) > blocks and max(counts) > 1  # blocks ran again with the tiles named
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                               sitk.GetArrayFromImage(mem.image), atol=1e-5)


def test_tile_slots_follow_the_tiled_layout_and_flags_name_their_tiles():
    tile, extent = 8, (20, 9, 30)
    lay = deform._tiled_layout(extent, tile, (0, 0, 0))
    slots = deform._tile_slots(lay, tile)
    assert slots.shape == (3, 2, 4)
    np.testing.assert_array_equal(np.sort(slots.ravel()), np.arange(slots.size))  # one slot per tile
    for t in np.ndindex(slots.shape):
        z, y, x = np.meshgrid(*(np.arange(a * tile, min((a + 1) * tile, n)) for a, n in zip(t, extent, strict=True)),
                              indexing="ij")
        elements = lay.z[z] + lay.y[y] + lay.x[x]  # the tile's voxels lie in its slot
        assert elements.min() >= slots[t] * tile**3 and elements.max() < (slots[t] + 1) * tile**3
    flags = np.zeros(slots.size, np.uint8)
    flags[slots[2, 1, 3]] = flags[slots[0, 0, 1]] = 1
    np.testing.assert_array_equal(deform._flagged_tiles(flags, lay, tile), [[0, 0, 1], [2, 1, 3]])


def test_chunked_tasks_list_every_chunk_once_in_a_compact_order():
    order = deform._chunk_order((100, 130, 70), 16)  # 7 x 9 x 5 chunks, none a power of 2
    assert order.shape == (7 * 9 * 5, 3)
    rank = np.full((7, 9, 5), -1)
    rank[tuple(order.T)] = np.arange(len(order))
    np.testing.assert_array_equal(np.sort(rank.ravel()), np.arange(len(order)))  # each chunk once
    # a chunk's neighbour along any axis comes a few tasks later or earlier (in row order, along
    # z it comes a whole slab of 45 chunks later, after the tiles they share have left the pool)
    for axis in range(3):
        assert np.median(np.abs(np.diff(rank, axis=axis))) <= 4


def test_chunked_runs_open_their_stores_once_and_forget_them(scene, stores, tmp_path, monkeypatch):
    """A run's tasks share the stores' opened groups (made once per process and run), which the
    run drops at its end; an object of another run is not served; only the latest runs are kept."""
    import zarr

    opened = []
    real_open = zarr.open_group
    monkeypatch.setattr(zarr, "open_group", lambda *a, **k: opened.append(k.get("store")) or real_open(*a, **k))
    rest_p, w_p = stores
    deform.deform_chunked(rest_p, w_p, scene.flex(40.0), tmp_path / "out.zarr", chunks=16)
    # the run checks the input stores and creates the output; its tasks then open each once (the
    # weights once more, for the first pass over their tiles)
    output = [str(p) for p in opened if str(p) not in (str(rest_p), str(w_p))]
    assert len(output) == 2 and output[0] == output[1]  # made, then opened once by the tasks
    assert sorted(str(p) for p in opened if str(p) not in output) == sorted([str(rest_p), str(w_p)] * 2 + [str(w_p)])
    assert not deform._OPENED._runs  # forgotten at the run's end
    made = []
    objects = deform._RunObjects(keep=2)
    for run in ("a", "a", "b", "c", "a"):
        objects.get(run, "x", lambda run=run: made.append(run) or run)
    assert made == ["a", "b", "c", "a"]  # "a" made once for its first two tasks, again after two newer runs
    assert list(objects._runs) == ["c", "a"]
    objects.forget("a")
    assert list(objects._runs) == ["c"]


class _CountingArray:
    """A store array that counts the tiles read from it."""

    def __init__(self, array: np.ndarray) -> None:
        self.array, self.shape, self.reads = array, array.shape, []

    def __getitem__(self, where):
        self.reads.append(tuple(s.start for s in where[:3]))
        return self.array[where]


def _pool_source(tile: int = 16, n: int = 4, k: int = 4, *, rest: bool = True):
    rng = np.random.default_rng(0)
    shape = (n * tile,) * 3
    idx = rng.integers(0, 16, (*shape, k), dtype=np.uint8)
    w = rng.random((*shape, k), dtype=np.float32)
    w[:, :, np.arange(shape[2]) % tile < tile // 2] = [1.0, 0.0, 0.0, 0.0]  # one-hot voxels in every tile
    image = rng.random(shape, dtype=np.float32) if rest else None
    source = deform._TileSource(shape, tile, _CountingArray(idx), w, image)
    return source, idx, w, image


def test_tile_pool_views_hold_the_stores_tiles_and_only_the_blocks_own():
    source, idx, w, image = _pool_source()
    tile = source.tile
    pool = deform._TilePool(100 * source.tile_bytes)
    other = pool.acquire("run", np.array([[1, 1, 1]]), source)  # another block's tile
    tiles = np.array([[0, 0, 0], [3, 3, 3], [0, 3, 2], [2, 1, 3]])
    read = pool.acquire("run", tiles, source)
    lay = read.layout
    for t, key in zip(tiles, deform._tile_keys(tiles), strict=True):
        part = pool._part(key)
        z, y, x = np.meshgrid(*(np.arange(a * tile, (a + 1) * tile) for a in t), indexing="ij")
        elements = lay.z[z] + lay.y[y] + lay.x[x]
        # each tile is one contiguous range of elements, holding the store's voxels as the layout says
        np.testing.assert_array_equal(np.sort(elements.ravel()), np.arange(part.start, part.stop))
        where = tuple(slice(int(a) * tile, (int(a) + 1) * tile) for a in t)
        np.testing.assert_array_equal(read.idx[elements], idx[where])
        np.testing.assert_array_equal(read.w[elements], w[where])
        np.testing.assert_array_equal(read.rest[elements], image[where])
        codes = read.onehot[elements]
        assert np.all(codes[:, :, : tile // 2] == idx[where][:, :, : tile // 2, 0] + 1)
        assert np.all(codes[:, :, tile // 2:] == preimage._NOT_ONE_HOT)
    # the other block's tile is in the pool, yet not loaded in this block's view (nor this one's in its)
    assert np.count_nonzero(read.onehot) == len(tiles) * tile**3
    assert np.count_nonzero(other.onehot) == tile**3
    assert read.idx is other.idx  # one pool, nothing copied but the one-hot codes
    assert len(source.indices.reads) == 5 and pool.held == 5 * source.tile_bytes


def test_tile_pool_without_one_hot_codes_holds_the_same_tiles_and_no_codes():
    # the scan conversion reads no one-hot codes: its tiles neither make nor hold them
    source, idx, w, image = _pool_source()
    bare = dataclasses.replace(source, one_hot=False)
    tile = bare.tile
    assert source.tile_bytes - bare.tile_bytes == tile**3
    assert len(bare.decode((1, 2, 3))) == len(source.decode((1, 2, 3))) - 1
    pool = deform._TilePool(100 * bare.tile_bytes)
    tiles = np.array([[0, 0, 0], [2, 1, 3]])
    read = pool.acquire("run", tiles, bare)
    assert read.onehot.size == 0 and pool.held == len(tiles) * bare.tile_bytes
    lay = read.layout
    for t in tiles:
        z, y, x = np.meshgrid(*(np.arange(a * tile, (a + 1) * tile) for a in t), indexing="ij")
        elements = lay.z[z] + lay.y[y] + lay.x[x]
        where = tuple(slice(int(a) * tile, (int(a) + 1) * tile) for a in t)
        np.testing.assert_array_equal(read.idx[elements], idx[where])
        np.testing.assert_array_equal(read.w[elements], w[where])
        np.testing.assert_array_equal(read.rest[elements], image[where])


def test_tile_pool_decodes_a_tile_once_and_evicts_the_least_recent_unpinned_tiles():
    source, idx, *_ = _pool_source()
    reads = source.indices.reads
    pool = deform._TilePool(3 * source.tile_bytes)
    a, b, c, d = np.array([[0, 0, 0]]), np.array([[0, 0, 1]]), np.array([[0, 0, 2]]), np.array([[0, 0, 3]])
    for t in (a, b, c, a):  # a read again: a hit, not decoded again, and now the most recent
        pool.acquire("run", t, source)
        pool.release("run", t)
    assert reads == [(0, 0, 0), (0, 0, 16), (0, 0, 32)]
    pool.acquire("run", d, source)  # 4 tiles > 3: b, the least recently used, goes
    pool.release("run", d)
    assert pool.held == 3 * source.tile_bytes
    view = pool.acquire("run", np.concatenate([a, c, d]), source)  # still there
    assert len(reads) == 4
    pool.release("run", np.concatenate([a, c, d]))
    view = pool.acquire("run", b, source)  # decoded again (a, released first, goes), and whole
    assert reads[-1] == (0, 0, 16) and len(reads) == 5
    np.testing.assert_array_equal(view.idx[pool._part((0, 0, 1))].reshape(16, 16, 16, 4), idx[:16, :16, 16:32])


def test_tile_pool_holds_blocks_back_until_their_tiles_fit_and_runs_a_large_one_alone():
    import threading

    source, *_ = _pool_source()
    pool = deform._TilePool(2 * source.tile_bytes)
    first = np.array([[0, 0, 0], [0, 0, 1]])
    pool.acquire("run", first, source)  # pinned: the pool is full
    got = threading.Event()

    def second() -> None:
        pool.acquire("run", np.array([[1, 1, 1]]), source)
        got.set()

    worker = threading.Thread(target=second, daemon=True)
    worker.start()
    assert not got.wait(0.2)  # its tile does not fit beside the pinned two: it waits
    pool.release("run", first)
    assert got.wait(5.0)
    worker.join(5.0)
    assert pool.held == 2 * source.tile_bytes  # one of the released tiles made room
    pool.release("run", np.array([[1, 1, 1]]))
    big = np.array([[0, 0, t] for t in range(4)])  # more than the whole pool: it runs alone
    pool.acquire("run", big, source)
    assert pool.held == 4 * source.tile_bytes
    pool.release("run", big)


def test_tile_pool_serves_no_tile_of_another_run_and_forgets_a_run_at_its_end():
    source, *_ = _pool_source()
    reads = source.indices.reads
    pool = deform._TilePool(10 * source.tile_bytes)
    t = np.array([[0, 0, 0]])
    pool.acquire("run-a", t, source)
    pool.release("run-a", t)
    view = pool.acquire("run-b", t, source)  # another run: decoded again, into a new pool
    assert reads == [(0, 0, 0), (0, 0, 0)] and pool.held == source.tile_bytes
    pool.forget("run-b")  # a block of run-b still pins its tile: nothing is dropped
    assert pool.held == source.tile_bytes
    pool.release("run-b", t)
    pool.forget("run-b")
    assert pool.held == 0
    assert np.count_nonzero(view.onehot) == source.tile**3  # a view outlives the pool's emptying


def _resident() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc (Linux) to read resident memory")
def test_tile_pool_memory_is_its_tiles_not_the_grid_and_evicted_tiles_give_it_back():
    tile, k, n = 64, 4, 4
    shape = (n * tile,) * 3
    idx = np.zeros((*shape, k), np.uint8)
    w = np.zeros((*shape, k), np.float32)
    w[..., 0] = 1.0
    source = deform._TileSource(shape, tile, idx, w, np.ones(shape, np.float32))
    per_tile = tile**3 * (4 * k + k + 1 + 4)  # weights, indices, one-hot codes, rest image
    assert source.tile_bytes == per_tile
    pool = deform._TilePool(4 * per_tile)
    pool.acquire("run", np.array([[0, 0, 0]]), source)  # the pool's arrays made, decoders warmed up
    pool.release("run", np.array([[0, 0, 0]]))
    tiles = np.array([[3, 3, 3], [0, 3, 2], [2, 1, 3]])
    before = _resident()
    view = pool.acquire("run", tiles, source)
    grown = _resident() - before
    data = len(tiles) * (per_tile + tile**3)  # and the view's own one-hot codes
    grid = n**3 * per_tile  # the pool spans the whole grid: 64 times a tile
    assert view.idx.shape[0] * (4 * k + k + 1 + 4) == grid
    assert grown < data + 8 * 2**20, (grown, data, grid)
    pool.release("run", tiles)
    del view
    far = np.array([[1, 2, t] for t in range(4)])
    before = _resident()
    pool.acquire("run", far, source)  # evicts all four others, whose pages go back
    assert pool.held == 4 * per_tile
    assert _resident() - before < per_tile + 8 * 2**20  # 4 tiles in (26 MB), 4 out (and a view's codes)


def test_local_cluster_path_equals_default(scene, stores, tmp_path):
    from distributed import Client, LocalCluster

    tr = scene.flex(20.0)
    default = deform.read_volume_zarr(deform.deform_chunked(*stores, tr, tmp_path / "a.zarr", chunks=16))
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        dist = deform.read_volume_zarr(deform.deform_chunked(*stores, tr, tmp_path / "b.zarr", chunks=16,
                                                             scheduler=client))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(dist), sitk.GetArrayFromImage(default))


def test_failed_chunked_run_leaves_no_store(scene, stores, tmp_path):
    import shutil

    rest = tmp_path / "rest.zarr"
    shutil.copytree(stores[0], rest)
    tr = scene.flex(10.0)
    dest = tmp_path / "out.zarr"
    deform.deform_chunked(rest, stores[1], tr, dest, chunks=16)
    before = sitk.GetArrayFromImage(deform.read_volume_zarr(dest))
    chunk = next(p for p in sorted((rest / "0").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"not a zstd chunk")
    with pytest.raises(Exception):  # noqa: B017 - whatever the codec raises
        deform.deform_chunked(rest, stores[1], tr, dest, chunks=16)
    # the previous store is untouched and no partial store is left beside it
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(dest)), before)
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []
    fresh = tmp_path / "fresh.zarr"
    with pytest.raises(Exception):  # noqa: B017
        deform.deform_chunked(rest, stores[1], tr, fresh, chunks=16)
    assert not fresh.exists()


def test_chunked_bad_stores(scene, stores, tmp_path):
    with pytest.raises(InputError, match="not found"):
        deform.deform_chunked(tmp_path / "nope.zarr", stores[1], scene.flex(1.0), tmp_path / "o.zarr")
    with pytest.raises(InputError, match="rest volume store"):
        deform.deform_chunked(stores[1] / "indices", stores[1], scene.flex(1.0), tmp_path / "o.zarr")
    with pytest.raises(InputError, match="rest volume store.*no image array '0'"):
        deform.deform_chunked(stores[1], stores[1], scene.flex(1.0), tmp_path / "o.zarr")


@pytest.mark.parametrize("method", ["scan", "fixed-point"])
def test_chunked_bone_index_out_of_range_names_the_store_and_writes_nothing(scene, stores, tmp_path, method):
    import shutil

    import zarr

    bad = tmp_path / "weights.zarr"
    shutil.copytree(stores[1], bad)
    indices = zarr.open_group(store=str(bad), mode="r+")["indices"]
    indices[20, 3, 5, 0] = len(scene.weights.bones)  # one voxel names a bone the store does not have
    out = tmp_path / "o.zarr"
    with pytest.raises(InputError, match=r"weights store .*weights\.zarr: bone index 2 out of range for 2 bones "
                                         r"\(in the tile of voxels \[16, 0, 0\] to \[21, 15, 15\], zyx\)"):
        deform.deform_chunked(stores[0], bad, scene.flex(30.0), out, chunks=16, method=method)
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["weights.zarr"]


def test_bone_priority_gives_posed_bone_voxels_their_bone(scene):
    """Where a bone is posed, its output voxels come from that bone, rigidly (exact labels)."""
    tr = scene.flex(60.0)
    labels = scene.labels
    moved = sitk.GetArrayFromImage(deform.deform_labels(labels, scene.weights, tr))
    lab = sitk.GetArrayFromImage(labels)
    for value, bone in ((1, "a"), (2, "b")):
        pts = grid_points(scene.grid)[lab == value]
        posed = pts @ tr[bone][:3, :3].T + tr[bone][:3, 3]
        idx = np.rint(physical_to_continuous_index(scene.grid, posed)).astype(int)
        ok = np.all((idx >= 0) & (idx < np.array(SIZE)), axis=1)
        got = moved[idx[ok, 2], idx[ok, 1], idx[ok, 0]]
        assert np.mean(got == value) > 0.9, (bone, np.mean(got == value))


# ----------------------------------------------------------------------------- body priority
FOLD_SHIFT_MM = 8.0


def _weights_of_b(wb: np.ndarray, grid: sitk.Image) -> VoxelWeights:
    """Weights of bones "a" and "b" where b's weight is ``wb`` (b listed first, then a)."""
    wb = wb.astype(np.float32)
    idx = np.stack([np.ones_like(wb), np.zeros_like(wb)], -1).astype(np.uint8)
    return VoxelWeights(idx, np.stack([wb, 1 - wb], -1), ["a", "b"], image_geometry(grid), method="test")


class FoldScene:
    """A body (t > 0 along the grid's y axis, textured) and air (t < 0, zero); bone "b" shifts
    everything by ``FOLD_SHIFT_MM`` into the air, the body carries 0.9 of it and the air 0.1 (no
    voxel is one-hot, as soft tissue and air are not), so output voxels with -6.2 < t < -1.8 have
    two pre-images: body (x = y + 0.9 s) and air (x = y + 0.1 s)."""

    def __init__(self):
        self.grid = _grid(angle=0.2)
        pts, self.center, self.axis, self.t = along_axis(self.grid, 1)
        inside = self.t > 0
        self.rest = self.image(np.where(inside, _texture(pts), 0.0).astype(np.float32))
        self.body = self.image(inside.astype(np.uint8))
        u = np.clip((self.t + 1.0) / 2.0, 0.0, 1.0)
        self.weights = _weights_of_b(0.1 + 0.8 * (3 * u**2 - 2 * u**3), self.grid)
        shift = np.eye(4)
        shift[:3, 3] = -FOLD_SHIFT_MM * self.axis
        self.transforms = {"a": np.eye(4), "b": shift}

    def image(self, array: np.ndarray) -> sitk.Image:
        img = sitk.GetImageFromArray(array)
        img.CopyInformation(self.grid)
        return img

    def folded_body(self) -> tuple[np.ndarray, np.ndarray]:
        """Output voxels in the fold whose body pre-image lies 2 voxels inside the grid, and the
        rest volume moved rigidly by 0.9 of the shift (the body's exact motion) there."""
        pts = grid_points(self.grid)
        pre = pts + 0.9 * FOLD_SHIFT_MM * self.axis
        u = physical_to_continuous_index(self.grid, pre)
        inside = np.all((u >= 2) & (u <= np.array(self.grid.GetSize()) - 3), axis=-1)
        moved = np.eye(4)
        moved[:3, 3] = -0.9 * FOLD_SHIFT_MM * self.axis
        return inside & (self.t > -5.5) & (self.t < -2.5), _rigid_reference(self.rest, moved, self.grid)


def test_body_priority_tissue_wins_over_air_where_the_mapping_folds():
    fold = FoldScene()
    where, expected = fold.folded_body()
    assert where.sum() > 200
    # both pre-images exist: the air one is where the body pre-image is not
    assert np.all(fold.t[where] + 0.1 * FOLD_SHIFT_MM < -1.0) and np.all(fold.t[where] + 0.9 * FOLD_SHIFT_MM > 1.0)
    res = deform.deform_volume(fold.rest, fold.weights, fold.transforms, body=fold.body)
    got = sitk.GetArrayFromImage(res.image)
    assert np.all(sitk.GetArrayFromImage(res.valid)[where] == 1)
    np.testing.assert_allclose(got[where], expected[where], atol=1e-2 * np.abs(expected[where]).max())
    # the labels take the same pre-images
    labels = fold.image((fold.t > 0).astype(np.uint16))
    moved = sitk.GetArrayFromImage(deform.deform_labels(labels, fold.weights, fold.transforms, body=fold.body))
    assert np.all(moved[where] == 1)


def test_body_priority_chunked_equals_in_memory(tmp_path):
    import zarr

    fold = FoldScene()
    rest = deform.write_volume_zarr(fold.rest, tmp_path / "rest.zarr", chunks=16, body=fold.body)
    weights = write_weights(fold.weights, tmp_path / "weights.zarr", chunks=16)
    mem = deform.deform_volume(fold.rest, fold.weights, fold.transforms, body=fold.body, segment=16,
                               method="fixed-point")
    out = deform.deform_chunked(rest, weights, fold.transforms, tmp_path / "out.zarr", chunks=16,
                                method="fixed-point")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                               sitk.GetArrayFromImage(mem.image), atol=1e-5)
    body_back = deform.read_volume_zarr(rest, array="labels/body/0")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(body_back), sitk.GetArrayFromImage(fold.body))
    # body=False leaves the store's mask aside: the in-memory result without a body, where the
    # folded voxels take their air pre-image
    bare = deform.deform_volume(fold.rest, fold.weights, fold.transforms, segment=16, method="fixed-point")
    out = deform.deform_chunked(rest, weights, fold.transforms, tmp_path / "bare.zarr", chunks=16, body=False,
                                method="fixed-point")
    got = sitk.GetArrayFromImage(deform.read_volume_zarr(out))
    np.testing.assert_allclose(got, sitk.GetArrayFromImage(bare.image), atol=1e-5)
    where, expected = fold.folded_body()
    assert np.abs(got[where] - expected[where]).max() > 0.1 * np.abs(expected[where]).max()
    assert "labels/body/0" in zarr.open_group(store=str(rest), mode="r")  # the store keeps its mask


def test_body_mask_on_another_grid_is_an_input_error():
    fold = FoldScene()
    other = sitk.Image([8, 8, 8], sitk.sitkUInt8)
    with pytest.raises(InputError, match="body mask"):
        deform.deform_volume(fold.rest, fold.weights, fold.transforms, body=other)


# ----------------------------------------------------------------------------- stretched tissue
STRETCH_RAMP_MM, STRETCH_SHIFT_MM = 3.0, 6.0


class StretchScene:
    """Bone "a" (s < -ramp/2) still, bone "b" (s > ramp/2) shifted by ``STRETCH_SHIFT_MM`` along s
    (the grid's x axis), the weight of b rising linearly over the ramp between them: the ramp's
    tissue stretches by 1 + shift/ramp = 3.  The fixed point x <- M(x)^-1 y multiplies its error
    by -shift/ramp = -2 there at every step, so it cannot find the pre-images that do exist:
    along s, output y = s + 3 (s + ramp/2) has the one pre-image s = (y - shift/2) / 3."""

    def __init__(self):
        self.grid = _grid(angle=0.25)
        _, self.center, self.axis, self.s = along_axis(self.grid, 0)
        self.weights = _weights_of_b(np.clip((self.s + STRETCH_RAMP_MM / 2) / STRETCH_RAMP_MM, 0.0, 1.0), self.grid)
        shift = np.eye(4)
        shift[:3, 3] = STRETCH_SHIFT_MM * self.axis
        self.transforms = {"a": np.eye(4), "b": shift}
        self.rest = sitk.GetImageFromArray(self.s.astype(np.float32))  # s itself: sampled exactly
        self.rest.CopyInformation(self.grid)

    def stretched(self) -> tuple[np.ndarray, np.ndarray]:
        """Output voxels whose pre-image lies 2 voxels inside the grid and more than a voxel (in
        the rest grid) inside the ramp, whose weights are linear in trilinear interpolation as
        well, and the s of that pre-image."""
        pts = grid_points(self.grid)
        y = (pts - self.center) @ self.axis
        s = (y - STRETCH_SHIFT_MM / 2) / (1 + STRETCH_SHIFT_MM / STRETCH_RAMP_MM)
        pre = pts + (s - y)[..., None] * self.axis
        u = physical_to_continuous_index(self.grid, pre)
        inside = np.all((u >= 2) & (u <= np.array(self.grid.GetSize()) - 3), axis=-1)
        return inside & (np.abs(s) < STRETCH_RAMP_MM / 2 - max(self.grid.GetSpacing())), s


def test_tissue_stretched_beyond_the_fixed_points_reach_has_pre_images(tmp_path):
    scene = StretchScene()
    where, expected = scene.stretched()
    assert where.sum() > 300
    for coarse in (4, 0):  # coarse nodes, and every voxel solved
        res = deform.deform_volume(scene.rest, scene.weights, scene.transforms, coarse=coarse, return_residual=True)
        assert np.all(sitk.GetArrayFromImage(res.valid)[where] == 1), coarse
        assert np.nanmax(res.residual_vox[where]) <= 0.05
        np.testing.assert_allclose(sitk.GetArrayFromImage(res.image)[where], expected[where], atol=0.02)
    rest = deform.write_volume_zarr(scene.rest, tmp_path / "rest.zarr", chunks=16)
    weights = write_weights(scene.weights, tmp_path / "weights.zarr", chunks=16)
    mem = deform.deform_volume(scene.rest, scene.weights, scene.transforms, segment=16, method="fixed-point")
    out = deform.deform_chunked(rest, weights, scene.transforms, tmp_path / "out.zarr", chunks=16,
                                method="fixed-point")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deform.read_volume_zarr(out, array="labels/valid/0")),
                                  sitk.GetArrayFromImage(mem.valid))
    np.testing.assert_allclose(sitk.GetArrayFromImage(deform.read_volume_zarr(out)),
                               sitk.GetArrayFromImage(mem.image), atol=1e-5)


# ----------------------------------------------------------------------------- scan conversion
def test_dense_sampling_is_the_layout_sampling_of_a_whole_array():
    """The scan conversion's sampler of a rest array held whole (products for the element
    offsets) gives exactly the layout-table sampler's values, trilinear values that agree with
    scipy's inside the grid (clamped within the outer half voxel), and the default outside; held
    as a box of the grid, the same values where the box holds the voxels needed, else none."""
    rng = np.random.default_rng(5)
    shape = (5, 6, 7)  # z, y, x
    rest = rng.random(shape).astype(np.float32)
    flat, full = rest.reshape(-1), np.asarray(shape, np.int64)
    layout, identity = deform._dense_layout(shape), np.eye(4)[:3].copy()  # physical = index
    held = preimage._dense_box(layout, full)
    assert held == (0, 0, 0, 5, 6, 7, True)
    start, size = (1, 2, 1), (3, 3, 4)  # a box of the grid (z, y, x)
    box = rest[1:4, 2:5, 1:5].reshape(-1).copy()
    box_held = preimage._dense_box(deform._dense_layout(size, np.asarray(start, np.int64)), full)
    assert box_held == (*start, *size, False)
    in_box = 0
    for nearest in (False, True):
        for x, y, z in rng.uniform(-1.0, 7.5, size=(300, 3)):
            value, inside, _ = preimage._sample(flat, layout, full, identity, x, y, z, nearest, -5.0)
            dense, dense_inside = preimage._sample_dense(flat, full, held, x, y, z, nearest, -5.0)
            assert (dense, dense_inside) == (value, inside)
            expected_inside = all(-0.5 <= c <= n - 0.5 for c, n in zip((x, y, z), shape[::-1], strict=True))
            assert dense_inside == expected_inside
            if not expected_inside:
                assert dense == -5.0
            elif not nearest:
                at = [[min(max(c, 0.0), n - 1.0)] for c, n in zip((z, y, x), shape, strict=True)]
                assert dense == pytest.approx(ndi.map_coordinates(rest.astype(np.float64), at, order=1)[0], abs=1e-6)
            # the box: the whole grid's value where it holds the voxels (cell corners, or the
            # nearest voxel) needed, else nothing
            sub, sub_inside = preimage._sample_dense(box, full, box_held, x, y, z, nearest, -5.0)
            if nearest:
                need = [(int(np.floor(min(max(c, 0.0), n - 1.0) + 0.5)),) for c, n in zip((z, y, x), shape, strict=True)]
            else:
                need = [(i0 := min(int(np.floor(min(max(c, 0.0), n - 1.0))), n - 2), i0 + 1)
                        for c, n in zip((z, y, x), shape, strict=True)]
            held_all = all(s0 <= i < s0 + n for idx, s0, n in zip(need, start, size, strict=True) for i in idx)
            assert sub_inside == (expected_inside and held_all)
            if sub_inside:
                in_box += 1
                assert sub == value
            else:
                assert sub == -5.0
    assert in_box > 10  # the box was sampled, not only missed


def test_kuhn_interpolation_is_affine_per_tetrahedron_and_agrees_across_a_shared_face():
    """The piecewise-affine map of a cell reproduces an affine map exactly and takes its corners'
    values at the corners; on a face shared by two cells both give the same value (no crack)."""
    from volpipe.scan_conversion import _kuhn

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    local = np.array([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], float)
    corner = np.empty((2, 2, 2, 3))
    for dx, dy, dz in local.astype(int):
        corner[dz, dy, dx] = a @ [dx, dy, dz] + b
    for t in rng.random((50, 3)):
        np.testing.assert_allclose(_kuhn(corner, *t), a @ t + b, atol=1e-12)
    field = rng.normal(size=(2, 2, 3, 3))  # values at the nodes of two cells side by side along x
    left, right = field[:, :, 0:2], field[:, :, 1:3]
    for ty, tz in rng.random((50, 2)):
        np.testing.assert_allclose(_kuhn(left, 1.0, ty, tz), _kuhn(right, 0.0, ty, tz), atol=1e-12)


def test_scan_conversion_and_fixed_point_agree(scene):
    tr = scene.flex(35.0, shift=(0.3, 0.2, -0.1))
    runs = [deform.deform_volume(scene.rest, scene.weights, tr, method=m, return_residual=True)
            for m in deform.METHODS]
    (vs, vf) = (sitk.GetArrayFromImage(r.valid) == 1 for r in runs)
    # where the fixed point's pre-image lies a voxel inside the rest grid (its rest index, moved)
    inner = vf.copy()
    for axis, n in enumerate(scene.rest.GetSize()[::-1]):
        index = scene.image(np.indices(vf.shape, dtype=np.float32)[axis])
        pre = sitk.GetArrayFromImage(deform.deform_volume(index, scene.weights, tr, method="fixed-point").image)
        inner &= (pre >= 1) & (pre <= n - 2)
    assert inner.mean() > 0.5
    assert np.mean(~vs[inner]) < 0.005
    assert np.mean(vs != vf) < 0.01
    both = vs & vf
    diff = np.abs(sitk.GetArrayFromImage(runs[0].image) - sitk.GetArrayFromImage(runs[1].image))[both]
    assert np.percentile(diff, 99) < 0.02 * float(np.ptp(sitk.GetArrayFromImage(scene.rest)))
    assert np.nanpercentile(runs[0].residual_vox[vs], 99) < 0.2


def test_scan_conversion_does_not_depend_on_the_threads(scene):
    import numba

    tr = scene.flex(50.0, shift=(0.3, 0.2, -0.1))
    before = numba.get_num_threads()
    try:
        runs = []
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            runs.append(deform.deform_volume(scene.rest, scene.weights, tr))
    finally:
        numba.set_num_threads(before)
    for got in ("image", "valid"):
        np.testing.assert_array_equal(*(sitk.GetArrayFromImage(getattr(r, got)) for r in runs))


def test_scan_conversion_needs_trilinear_weights(scene):
    with pytest.raises(InputError, match="weight_interpolation"):
        deform.deform_volume(scene.rest, scene.weights, scene.flex(10.0), weight_interpolation="nearest")
    with pytest.raises(InputError, match="method"):
        deform.deform_volume(scene.rest, scene.weights, scene.flex(10.0), method="newton")


@pytest.mark.parametrize("degrees, with_body", [(35.0, True), (60.0, False)])
def test_cells_scanned_by_one_affine_map_lose_no_voxel_of_their_tetrahedra(scene, degrees, with_body, monkeypatch):
    """A linear cell whose corners one affine map fits within what its error budget leaves is
    scanned as one region, a little wider than its own: every output voxel that the cells'
    tetrahedra give a pre-image still gets one, its residual grows by at most that budget, no
    voxel of the margin takes a pre-image beyond the residual bound, and the image barely
    changes."""
    tr = scene.flex(degrees, shift=(0.3, 0.2, -0.1))
    body = scene.image((np.abs(scene.s) < 11.0).astype(np.uint8)) if with_body else None
    budgets = []
    real = deform._affine_budget
    monkeypatch.setattr(deform, "_affine_budget", lambda *a, **k: budgets.append(real(*a, **k)) or budgets[-1])
    whole = deform.deform_volume(scene.rest, scene.weights, tr, body=body, return_residual=True)
    monkeypatch.setattr(deform, "_affine_budget", lambda plan, *a, **k: np.full(plan.shape, -1.0))
    tets = deform.deform_volume(scene.rest, scene.weights, tr, body=body, return_residual=True)
    (budget,) = budgets
    # half of what a linear cell may still take: 3 x tolerance (0.05), in the air half max_residual (0.5)
    assert np.mean(budget >= 0) > 0.3 and 0 < budget.max() <= 0.5 * (0.25 if with_body else 0.15) + 1e-12
    v_whole, v_tets = (sitk.GetArrayFromImage(r.valid) > 0 for r in (whole, tets))
    assert not np.any(v_tets & ~v_whole)
    both = v_whole & v_tets
    diff = np.abs(sitk.GetArrayFromImage(whole.image) - sitk.GetArrayFromImage(tets.image))[both]
    assert diff.max() > 0  # some cells took one map
    assert diff.max() < 0.002 * float(np.ptp(sitk.GetArrayFromImage(scene.rest)))
    assert np.all(whole.residual_vox[both] <= tets.residual_vox[both] + budget.max() + 1e-6)
    assert np.nanmax(whole.residual_vox[v_whole]) <= 0.5 + 1e-6


def test_cut_cells_meet_whole_cells_without_cracks(monkeypatch):
    """Stretched tissue: the cells of the ramp are cut into sub-cells beside cells that are not;
    every output voxel whose exact pre-image lies inside the grid gets one, within the residual
    bound, and the same value as that pre-image gives."""
    scene = StretchScene()
    plans = []
    real = deform._cell_plan
    monkeypatch.setattr(deform, "_cell_plan", lambda *a, **k: plans.append(real(*a, **k)) or plans[-1])
    res = deform.deform_volume(scene.rest, scene.weights, scene.transforms, return_residual=True)
    from volpipe.scan_conversion import _FINE

    assert np.any(plans[0] == _FINE) and np.any(plans[0] != _FINE)
    pts = grid_points(scene.grid)
    y = (pts - scene.center) @ scene.axis
    ramp_end = STRETCH_RAMP_MM / 2
    s = np.where(y < -ramp_end, y, np.where(y > ramp_end + STRETCH_SHIFT_MM, y - STRETCH_SHIFT_MM,
                                            (y - STRETCH_SHIFT_MM / 2) / (1 + STRETCH_SHIFT_MM / STRETCH_RAMP_MM)))
    u = physical_to_continuous_index(scene.grid, pts + (s - y)[..., None] * scene.axis)
    inside = np.all((u >= 1) & (u <= np.array(scene.grid.GetSize()) - 2), axis=-1)
    valid = sitk.GetArrayFromImage(res.valid) == 1
    assert inside.sum() > 2000 and np.all(valid[inside])
    assert np.nanmax(res.residual_vox[valid]) <= 0.5
    away = inside & (np.abs(np.abs(s) - ramp_end) > max(scene.grid.GetSpacing()))  # from the ramp's kinks
    np.testing.assert_allclose(sitk.GetArrayFromImage(res.image)[away], s[away], atol=0.02)


def _polish_arrays(grid: sitk.Image, w_bone1: np.ndarray, transforms: list[np.ndarray]) -> tuple:
    """The arrays that :func:`volpipe.scan_conversion._polish` reads after its tolerances (opm to
    nscratch), for the output grid equal to the weight grid ``grid``, two bones and bone 1's
    weight ``w_bone1`` (zyx) at each voxel."""
    g = deform._grid_of(grid)
    idx = np.zeros((*w_bone1.shape, 2), np.uint8)
    idx[..., 1] = 1
    w = np.stack([1.0 - w_bone1, w_bone1], -1).astype(np.float32)
    mats = deform._bone_matrices(["a", "b"], {"a": transforms[0], "b": transforms[1]}, "test")
    acc, touched, m = preimage._blend_scratch(2, 2)
    return (g.to_phys[:3].copy(), g.to_index[:3].copy(), np.ascontiguousarray(g.to_index[:3, :3]), g.to_index[:3].copy(),
            np.asarray(g.shape, np.int64), deform._dense_layout(g.shape), idx.reshape(-1, 2), w.reshape(-1, 2),
            mats.forward, mats.dual_quat, deform.BLENDS.index("linear"), acc, touched, m, np.empty(3), np.empty(3),
            np.zeros(0, np.uint8), np.empty(15))


def test_polish_falls_back_to_newton_where_the_chord_iteration_cycles():
    """Tissue stretched 2.5 times along a weight ramp, and a tetrahedron's chord (its affine
    inverse) that does not know it (that of an unstretched tetrahedron): from the first bone's
    rigid pre-image the chord iteration jumps between two points and never comes near, so only
    the damped Newton fallback can give the pre-image, which is known in closed form."""
    from volpipe import scan_conversion

    grid = _grid(size=(16, 6, 6))
    ramp_lo, ramp_len, shift = 3.0, 6.0, 9.0  # voxels along the grid's x axis
    xs = np.arange(16, dtype=float)
    w_bone1 = np.broadcast_to(np.clip((xs - ramp_lo) / ramp_len, 0.0, 1.0), (6, 6, 16))
    to_phys = deform._grid_of(grid).to_phys
    move = np.eye(4)
    move[:3, 3] = to_phys[:3, 0] * shift  # bone b: `shift` voxels along x
    arrays = _polish_arrays(grid, w_bone1, [np.eye(4), move])
    target = (8.0, 2.0, 3.0)  # output voxel (x, y, z); its pre-image has x + shift * w(x) = 8
    exact_x = (target[0] + shift * ramp_lo / ramp_len) / (1.0 + shift / ramp_len)
    exact = to_phys[:3] @ np.array([exact_x, target[1], target[2], 1.0])
    start = to_phys[:3] @ np.array([*target, 1.0])  # bone a's (the identity's) rigid pre-image
    unstretched = tuple(to_phys[:3, :3].ravel())  # output index offset -> rest offset in mm
    iterations, tol, max_res = 12, 0.05, 0.5

    # the chord iteration alone ends far from the pre-image
    oti, blend_arrays = arrays[1], arrays[3:14]  # wpi to m
    w = start.copy()
    for _ in range(iterations):
        f = np.array(scan_conversion._forward_point(*w, oti, *blend_arrays))
        w = w + to_phys[:3, :3] @ (np.array(target) - f)
    assert np.linalg.norm(np.array(target) - f) > 2.0

    found, *point = scan_conversion._polish(*target, *start, unstretched, tol, max_res, tol, iterations, *arrays)
    assert found
    np.testing.assert_allclose(point, exact, atol=tol * min(grid.GetSpacing()))
    # the tetrahedron's true chord converges by itself, to the same point
    stretched = tuple((to_phys[:3, :3] @ np.diag([1.0 / (1.0 + shift / ramp_len), 1.0, 1.0])).ravel())
    found, *point = scan_conversion._polish(*target, *start, stretched, tol, max_res, tol, iterations, *arrays)
    assert found
    np.testing.assert_allclose(point, exact, atol=tol * min(grid.GetSpacing()))


def _truncated_chain(k: int) -> tuple[sitk.Image, VoxelWeights, sitk.Image, dict[str, np.ndarray]]:
    """Four bones (a chain of three along the grid's x axis and one beside it) in a body of
    flesh 3 mm around them, in air; weights a softmax of the distance to each bone (3 mm) kept
    to the top ``k`` bones (one-hot within 1.5 mm of a bone), so that bones enter and leave the
    kept ones all through the air; the chain and the side bone flexed by tens of degrees."""
    grid = _grid(size=(48, 40, 24), spacing=(1.0, 0.9, 1.1), origin=(5.0, -3.0, 2.0), angle=0.3)
    pts, center, ax, _ = along_axis(grid, 0)
    frame = np.array(grid.GetDirection()).reshape(3, 3)
    length = 12.0
    starts = [center - 1.5 * length * ax, center - 0.5 * length * ax, center + 0.5 * length * ax,
              center - 0.5 * length * ax + 12.0 * frame[:, 1]]
    dist = []
    for a in starts:
        t = np.clip((pts - a) @ ax / length, 0.0, 1.0)
        dist.append(np.linalg.norm(pts - (a + t[..., None] * length * ax), axis=-1))
    dist = np.stack(dist, -1)
    order = np.argsort(dist, axis=-1, kind="stable")[..., :k]
    near = np.take_along_axis(dist, order, -1)
    w = np.exp(-(near - near[..., :1]) / 3.0)
    w /= w.sum(-1, keepdims=True)
    w[near[..., 0] < 1.5] = np.eye(k)[0]
    weights = VoxelWeights(order.astype(np.uint8), w.astype(np.float32), ["a", "b", "c", "d"],
                           image_geometry(grid), method="test")
    inside = (dist.min(-1) < 3.0).astype(np.uint8)
    texture = 100 + 20 * np.sin(0.4 * pts[..., 0]) * np.cos(0.3 * pts[..., 1])
    rest = on_grid(np.where(inside > 0, texture, 0.0).astype(np.float32), grid)
    flex = frame[:, 2]
    b = rigid_matrix(rotation_matrix(flex, np.radians(40.0)), np.zeros(3), center=starts[1])
    transforms = {"a": np.eye(4), "b": b,
                  "c": b @ rigid_matrix(rotation_matrix(flex, np.radians(50.0)), np.zeros(3), center=starts[2]),
                  "d": rigid_matrix(rotation_matrix(frame[:, 1], np.radians(25.0)), np.zeros(3), center=starts[3])}
    return rest, weights, on_grid(inside, grid), transforms


def test_scan_gives_no_pre_image_beyond_the_residual_bound_where_truncated_weights_bend(monkeypatch):
    """Weights kept to the top 2 of 4 bones: where a bone enters or leaves the kept ones, the blend
    bends within a voxel, between an air cell's test voxels.  Such cells are polished voxel by
    voxel, so every output voxel with a pre-image is within max_residual of its pre-image's
    blend; kept linear (as a cell's test voxels alone would have them), some are not."""
    rest, weights, body, transforms = _truncated_chain(2)
    plans = []
    real = deform._cell_plan
    monkeypatch.setattr(deform, "_cell_plan", lambda *a, **k: plans.append((a, real(*a, **k))) or plans[-1][1])
    res = deform.deform_volume(rest, weights, transforms, body=body, return_residual=True)
    (err, _, klass, changes), plan = plans[-1]
    from volpipe.scan_conversion import _AIR, _POLISH

    # air cells whose test voxels alone would keep them linear are polished
    assert np.any((klass == _AIR) & changes & (err <= deform._SCAN_AIR_KEPT * 0.5) & (plan == _POLISH))
    valid = sitk.GetArrayFromImage(res.valid) == 1
    assert valid.mean() > 0.4
    assert np.nanmax(res.residual_vox[valid]) <= 0.5
    # the same cells kept linear
    monkeypatch.setattr(deform, "_cell_plan", lambda err, rigid, klass, changes, **k:
                        real(err, rigid, klass, np.zeros_like(changes), **k))
    linear = deform.deform_volume(rest, weights, transforms, body=body, return_residual=True)
    kept = sitk.GetArrayFromImage(linear.valid) == 1
    assert np.nanmax(linear.residual_vox[kept]) > 1.0
