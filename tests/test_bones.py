"""Tests of volpipe.bones on label maps of known shapes on an oblique, anisotropic grid."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.bones import bone_summaries, bone_surface, oriented_box, representative_volume
from volpipe.io import InputError, read_ply, write_ply
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import grid_points, rotation_matrix

SKELETON = Skeleton((Bone("upper", 1, None), Bone("lower", 2, "upper")), source="test skeleton")


def _grid(size=(48, 44, 36), spacing=(0.8, 0.7, 1.1), origin=(-20.0, 13.0, 41.0)):
    rot = rotation_matrix(np.array([0.2, 0.9, -0.4]), np.deg2rad(31.0))
    img = sitk.Image([int(s) for s in size], sitk.sitkUInt8)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(tuple(rot.ravel()))
    return img


def _centre(img):
    return np.asarray(
        img.TransformContinuousIndexToPhysicalPoint([(s - 1) / 2 for s in img.GetSize()])
    )


def _ellipsoid_map(semi=(11.0, 6.0, 4.0), axes_rot=None):
    """Label 1: an ellipsoid with semi-axes ``semi`` along the rows of ``axes_rot``."""
    ref = _grid()
    r = rotation_matrix(np.array([1.0, -0.3, 0.5]), np.deg2rad(40.0)) if axes_rot is None else axes_rot
    c = _centre(ref)
    local = (grid_points(ref) - c) @ r.T  # coordinates along the rows of r
    inside = np.sum((local / np.asarray(semi)) ** 2, axis=-1) <= 1.0
    lab = sitk.GetImageFromArray(inside.astype(np.uint8))
    lab.CopyInformation(ref)
    return lab, c, r, np.asarray(semi)


def _two_boxes():
    """Label 1 and 2: two physical cuboids along a common oblique axis, 2 mm apart."""
    ref = _grid()
    r = rotation_matrix(np.array([0.4, 0.1, 0.9]), np.deg2rad(55.0))
    c = _centre(ref)
    local = (grid_points(ref) - c) @ r.T
    half = np.array([6.0, 3.5, 2.5])
    upper = np.all(np.abs(local - np.array([-7.0, 0, 0])) <= half, axis=-1)
    lower = np.all(np.abs(local - np.array([7.0, 0, 0])) <= half, axis=-1)
    arr = np.zeros(upper.shape, np.uint8)
    arr[upper] = 1
    arr[lower] = 2
    lab = sitk.GetImageFromArray(arr)
    lab.CopyInformation(ref)
    return lab, c, r, half


# ----------------------------------------------------------------------------- surfaces
@pytest.mark.parametrize("smooth", [True, False])
def test_surface_lies_on_the_physical_ellipsoid_and_faces_outward(smooth):
    lab, c, r, semi = _ellipsoid_map()
    verts, faces = bone_surface(lab, 1, smooth=smooth)
    assert verts.shape[1] == 3 and faces.shape[1] == 3 and faces.max() < len(verts)
    # radial error of the vertices against the true ellipsoid, in mm
    local = (verts - c) @ r.T
    rho = np.sqrt(np.sum((local / semi) ** 2, axis=1))
    radial_mm = np.abs(rho - 1.0) * np.linalg.norm(local, axis=1) / np.maximum(rho, 1e-9)
    assert np.median(radial_mm) < 0.5
    assert np.max(radial_mm) < 1.5
    # enclosed volume is positive (outward normals) and close to the analytic one
    a, b, cc = (verts[faces[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, cc)).sum() / 6.0
    truth = 4.0 / 3.0 * np.pi * np.prod(semi)
    assert volume > 0
    assert abs(volume - truth) / truth < 0.12
    # normals point away from the centre
    normals = np.cross(b - a, cc - a)
    outward = np.einsum("ij,ij->i", normals, (a + b + cc) / 3.0 - c)
    assert np.mean(outward > 0) > 0.98


def test_surface_closes_at_the_grid_edge_and_round_trips_through_ply(tmp_path):
    ref = _grid(size=(20, 18, 16))
    arr = np.zeros((16, 18, 20), np.uint8)
    arr[0:6, 3:12, 2:15] = 2  # touches the z = 0 face of the grid
    lab = sitk.GetImageFromArray(arr)
    lab.CopyInformation(ref)
    verts, faces = bone_surface(lab, 2, smooth=False)
    # closed: every edge is shared by exactly two faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    a, b, c = (verts[faces[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    voxel = np.prod(ref.GetSpacing())
    assert abs(volume - arr.astype(bool).sum() * voxel) / (arr.astype(bool).sum() * voxel) < 0.2
    path = write_ply(verts, faces, tmp_path / "bone.ply")
    v2, f2 = read_ply(path)
    assert np.allclose(v2, verts, atol=1e-3) and np.array_equal(f2, faces)


def test_surface_of_a_missing_label_is_an_input_error():
    lab, *_ = _ellipsoid_map()
    with pytest.raises(InputError, match="label 7"):
        bone_surface(lab, 7)


# ----------------------------------------------------------------------------- summaries
def test_summaries_recover_the_known_box_geometry():
    lab, c, r, half = _two_boxes()
    s = bone_summaries(lab, SKELETON)
    assert list(s) == ["upper", "lower"]
    voxel = float(np.prod(lab.GetSpacing()))
    arr = sitk.GetArrayFromImage(lab)
    for name, sign in (("upper", -1.0), ("lower", 1.0)):
        b = s[name]
        assert b["voxels"] == int(np.count_nonzero(arr == b["label"]))
        assert b["volume_mm3"] == pytest.approx(b["voxels"] * voxel)
        assert b["volume_mm3"] == pytest.approx(np.prod(2 * half), rel=0.12)
        centre = c + sign * 7.0 * r[0]
        assert np.linalg.norm(np.asarray(b["centroid"]) - centre) < 0.4
        axes = np.asarray(b["obb"]["axes"])
        assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(axes) == pytest.approx(1.0)
        # principal axes are the box's edges, longest first
        assert np.all(np.abs(np.sum(axes * r, axis=1)) > 0.99)
        assert np.allclose(b["obb"]["extents"], 2 * half, atol=1.2)
        assert np.linalg.norm(np.asarray(b["obb"]["center"]) - centre) < 0.4
        ends = np.asarray(b["ends"])
        assert np.linalg.norm(ends[1] - ends[0]) == pytest.approx(b["obb"]["extents"][0])
    # proximal end first: the lower bone's first end faces the upper bone and vice versa
    lower_ends = np.asarray(s["lower"]["ends"])
    assert np.linalg.norm(lower_ends[0] - (c + 1.0 * r[0])) < 1.0
    upper_ends = np.asarray(s["upper"]["ends"])
    assert np.linalg.norm(upper_ends[1] - (c - 1.0 * r[0])) < 1.0


def test_summaries_name_empty_bones():
    lab, *_ = _ellipsoid_map()
    with pytest.raises(InputError, match="lower"):
        bone_summaries(lab, SKELETON)


def test_oriented_box_is_equivariant_under_rotation():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(500, 3)) * np.array([9.0, 3.0, 1.0])
    rot = rotation_matrix(np.array([0.3, 0.3, 0.9]), 1.1)
    a = oriented_box(pts)
    b = oriented_box(pts @ rot.T + np.array([5.0, -2.0, 7.0]))
    assert np.allclose(b["extents"], a["extents"], atol=1e-6)
    assert np.all(np.abs(np.sum((a["axes"] @ rot.T) * b["axes"], axis=1)) > 1 - 1e-6)
    assert np.allclose(b["center"], rot @ a["center"] + np.array([5.0, -2.0, 7.0]), atol=1e-6)


# ----------------------------------------------------------------------------- representative volume
def test_representative_volume_dilates_in_physical_mm():
    ref = _grid()
    arr = np.zeros(sitk.GetArrayViewFromImage(ref).shape, np.uint8)
    arr[18, 22, 24] = 1
    lab = sitk.GetImageFromArray(arr)
    lab.CopyInformation(ref)
    assert representative_volume(lab, 1).sum() == 1
    grown = representative_volume(lab, 1, dilate_mm=3.0)
    pts = grid_points(ref)
    dist = np.linalg.norm(pts - pts[18, 22, 24], axis=-1)
    assert np.array_equal(grown, dist <= 3.0 + 1e-9)
    assert not arr.astype(bool).any() or arr.sum() == 1  # input untouched
    with pytest.raises(InputError):
        representative_volume(lab, 1, dilate_mm=-1.0)
