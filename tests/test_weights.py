"""Tests of volpipe.weights on small synthetic label maps built in code."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import InputError
from volpipe.preimage import _ONE_HOT_EPS
from volpipe.skeleton import Bone, Skeleton
from volpipe.spatial import grid_points, physical_to_continuous_index, rotation_matrix
from volpipe.weights import (
    _SOFT_FLOOR,
    VoxelWeights,
    compute_weights,
    dense_weights,
    read_weights,
    write_weights,
)

OBLIQUE = rotation_matrix(np.array([0.4, -0.3, 1.0]), np.radians(25.0))
TWO = Skeleton((Bone("upper", 3), Bone("lower", 7, parent="upper")), source="test skeleton")


IDENTITY = np.eye(3)


def _grid(size_xyz, spacing, direction=IDENTITY, origin=(12.0, -30.0, 7.5)) -> sitk.Image:
    image = sitk.Image([int(s) for s in size_xyz], sitk.sitkUInt8)
    image.SetSpacing(tuple(float(s) for s in spacing))
    image.SetDirection(tuple(np.asarray(direction, dtype=float).ravel()))
    image.SetOrigin(tuple(float(v) for v in origin))
    return image


def _on(reference: sitk.Image, array: np.ndarray) -> sitk.Image:
    image = sitk.GetImageFromArray(np.ascontiguousarray(array, dtype=np.uint8))
    image.CopyInformation(reference)
    return image


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = np.asarray(b, float) - np.asarray(a, float)
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _rod(reference: sitk.Image, centre: np.ndarray, axis: np.ndarray):
    """Physical rod (radius 6 mm, 44 mm long) with two 3 mm bones at its ends; labels 3 and 7."""
    pts = grid_points(reference)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    body = _segment_distance(pts, centre - 22 * axis, centre + 22 * axis) < 6.0
    labels = np.zeros(body.shape, np.uint8)
    labels[_segment_distance(pts, centre - 20 * axis, centre - 8 * axis) < 3.0] = 3
    labels[_segment_distance(pts, centre + 8 * axis, centre + 20 * axis) < 3.0] = 7
    return _on(reference, labels), _on(reference, body)


@pytest.fixture(scope="module")
def oblique_rod():
    ref = _grid((30, 26, 22), (2.0, 1.5, 2.5), OBLIQUE)
    centre = np.array(ref.TransformContinuousIndexToPhysicalPoint((14.5, 12.5, 10.5)))
    axis = OBLIQUE @ np.array([1.0, 0.3, 0.2])
    labels, body = _rod(ref, centre, axis)
    return labels, body, centre, axis / np.linalg.norm(axis)


def _check_invariants(vw: VoxelWeights, labels: sitk.Image, skeleton: Skeleton) -> None:
    lab = sitk.GetArrayFromImage(labels)
    assert vw.indices.dtype == np.uint8 and vw.weights.dtype == np.float32
    assert vw.indices.shape == (*lab.shape, vw.max_influences) == vw.weights.shape
    assert vw.weights.min() >= 0.0 and vw.weights.max() <= 1.0
    np.testing.assert_allclose(vw.weights.sum(axis=-1), 1.0, atol=1e-4)
    assert np.all(np.diff(vw.weights, axis=-1) <= 1e-7), "slots must be ordered by decreasing weight"
    unused = vw.weights == 0
    assert np.all(np.where(unused, vw.indices == vw.indices[..., :1], True)), "unused slots -> best bone"
    for j, name in enumerate(vw.bones):
        bone = lab == skeleton.labels[name]
        assert np.all(vw.indices[bone, 0] == j) and np.all(vw.weights[bone, 0] == 1.0)
    # one-hot means bone (the deform stage gives such voxels the bone's priority in folds)
    w = vw.weights
    one_hot = (w.max(axis=-1) >= 1.0 - _ONE_HOT_EPS) & (w.sum(axis=-1) - w.max(axis=-1) <= _ONE_HOT_EPS)
    assert not np.any(one_hot & (lab == 0)), "a voxel that is not bone has one-hot weights"


@pytest.mark.parametrize("method", ["harmonic", "rbf", "rbf-local"])
@pytest.mark.parametrize("factor", [1, 2])
def test_invariants_on_oblique_grid(oblique_rod, method, factor):
    labels, body, _, _ = oblique_rod
    local = {"rbf_neighbors": 40} if method == "rbf-local" else {}
    method = method.removesuffix("-local")
    vw = compute_weights(labels, body, TWO, method=method, factor=factor, **local)
    assert vw.bones == TWO.names and vw.geometry["size"] == list(labels.GetSize())
    _check_invariants(vw, labels, TWO)


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_monotone_falloff_along_the_rod(oblique_rod, method):
    labels, body, centre, axis = oblique_rod
    vw = compute_weights(labels, body, TWO, method=method, factor=1)
    dense = dense_weights(vw)
    s = np.linspace(-7.0, 7.0, 15)  # the soft tissue between the two bones' ends
    line = centre + s[:, None] * axis
    ijk = np.rint(physical_to_continuous_index(labels, line)).astype(int)
    w_upper = dense[ijk[:, 2], ijk[:, 1], ijk[:, 0], 0]
    assert w_upper[0] > 0.75 and w_upper[-1] < 0.25
    # nearest-voxel sampling on the oblique grid may step sideways: allow a tiny wobble
    assert np.all(np.diff(w_upper) <= 0.02), np.round(w_upper, 3)
    assert w_upper[0] - w_upper[-1] > 0.5


def test_symmetric_configuration_gives_mirrored_weights():
    ref = _grid((32, 14, 12), (1.0, 1.25, 1.5))
    pts = grid_points(ref)
    mid = np.array(ref.TransformContinuousIndexToPhysicalPoint((15.5, 6.5, 5.5)))
    ax = np.array([1.0, 0.0, 0.0])
    body = _segment_distance(pts, mid - 15 * ax, mid + 15 * ax) < 6.0
    body[:, 9:, 12:20] = True  # a lump in the middle, symmetric in x
    labels = np.zeros(body.shape, np.uint8)
    labels[_segment_distance(pts, mid - 13 * ax, mid - 5 * ax) < 2.5] = 3
    labels[_segment_distance(pts, mid + 5 * ax, mid + 13 * ax) < 2.5] = 7
    for factor in (1, 2):
        vw = compute_weights(_on(ref, labels), _on(ref, body), TWO, factor=factor)
        d = dense_weights(vw)
        np.testing.assert_allclose(d[..., 0], d[:, :, ::-1, 1], atol=1e-4)


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_anisotropic_oblique_grid_matches_isotropic_reference(method):
    """The same physical scene on an isotropic grid and on an anisotropic oblique one.

    (Measured: mean 0.014, max 0.08; a stencil ignoring the anisotropy gives mean 0.13.)
    """
    centre = np.array([5.0, -3.0, 20.0])
    a, b = centre + [-9.0, 0.0, -6.0], centre + [9.0, 0.0, 6.0]

    def scene(ref):
        pts = grid_points(ref)
        body = np.max(np.abs(pts - centre), axis=-1) < 14.0
        labels = np.zeros(body.shape, np.uint8)
        labels[np.linalg.norm(pts - a, axis=-1) < 3.0] = 3
        labels[np.linalg.norm(pts - b, axis=-1) < 3.0] = 7
        return _on(ref, labels), _on(ref, body)

    iso = _grid((36, 36, 36), (1.0, 1.0, 1.0), origin=centre - 17.5)
    rot = rotation_matrix(np.array([0.0, 1.0, 0.2]), np.radians(30.0))
    aniso = _grid((40, 20, 14), (0.9, 1.8, 2.7), rot)
    aniso.SetOrigin(tuple(centre - rot @ (np.array([19.5, 9.5, 6.5]) * [0.9, 1.8, 2.7])))
    ref_w = dense_weights(compute_weights(*scene(iso), TWO, method=method, factor=1))[..., 0]
    labels, body = scene(aniso)
    test_w = dense_weights(compute_weights(labels, body, TWO, method=method, factor=1))[..., 0]
    # compare at the soft-tissue voxels well inside the body, away from the voxelised bones
    pts = grid_points(aniso)
    inner = np.max(np.abs(pts - centre), axis=-1) < 11.0
    inner &= (np.linalg.norm(pts - a, axis=-1) > 5.0) & (np.linalg.norm(pts - b, axis=-1) > 5.0)
    ijk = np.rint(physical_to_continuous_index(iso, pts[inner])).astype(int)
    ref_at = ref_w[ijk[:, 2], ijk[:, 1], ijk[:, 0]]
    diff = np.abs(test_w[inner] - ref_at)
    assert diff.mean() < 0.04 and diff.max() < 0.15, (diff.mean(), diff.max())


def test_refinement_brings_a_coarse_solve_close_to_the_full_one(oblique_rod):
    labels, body, _, _ = oblique_rod
    inside = (sitk.GetArrayFromImage(body) > 0) & (sitk.GetArrayFromImage(labels) == 0)
    full = dense_weights(compute_weights(labels, body, TWO, factor=1))[inside]
    errors = {}
    for refine in (0, 16):
        coarse = dense_weights(compute_weights(labels, body, TWO, factor=2, refine=refine))[inside]
        errors[refine] = np.abs(coarse - full).max()
    assert errors[16] < 0.6 * errors[0] and errors[16] < 0.1, errors


def test_harmonic_has_lower_dirichlet_energy_than_rbf(oblique_rod):
    labels, body, _, _ = oblique_rod
    lab = sitk.GetArrayFromImage(labels)
    inside = (sitk.GetArrayFromImage(body) > 0) | (lab > 0)
    h = np.array(labels.GetSpacing())[::-1]

    def energy(vw):
        d = dense_weights(vw).astype(float)
        total = 0.0
        for axis in range(3):
            both = np.logical_and(np.take(inside, range(inside.shape[axis] - 1), axis=axis),
                                  np.take(inside, range(1, inside.shape[axis]), axis=axis))
            total += np.sum(np.diff(d, axis=axis)[both] ** 2) / h[axis] ** 2
        return total

    e_h = energy(compute_weights(labels, body, TWO, method="harmonic", factor=1))
    e_r = energy(compute_weights(labels, body, TWO, method="rbf", factor=1, rbf_centers=10_000))
    assert e_h < e_r


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_surface_features_pull_the_weights(oblique_rod, method):
    labels, body, centre, axis = oblique_rod
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    ring = np.array([centre + 5.5 * (np.cos(t) * side + np.sin(t) * np.cross(axis, side))
                     for t in np.linspace(0, 2 * np.pi, 24, endpoint=False)])
    sw = np.tile([0.9, 0.1], (len(ring), 1))
    plain = dense_weights(compute_weights(labels, body, TWO, method=method, factor=1))
    pulled = dense_weights(compute_weights(labels, body, TWO, method=method, factor=1,
                                           surface_points=ring, surface_weights=sw,
                                           surface_stiffness=10.0))
    ijk = np.rint(physical_to_continuous_index(labels, ring)).astype(int)
    at_plain = plain[ijk[:, 2], ijk[:, 1], ijk[:, 0], 0]
    at_pulled = pulled[ijk[:, 2], ijk[:, 1], ijk[:, 0], 0]
    assert abs(at_plain.mean() - 0.5) < 0.1  # the ring is half-way between the bones
    assert at_pulled.mean() > 0.75 and at_pulled.mean() > at_plain.mean() + 0.25
    c = np.rint(physical_to_continuous_index(labels, centre[None])).astype(int)[0]
    assert pulled[c[2], c[1], c[0], 0] > plain[c[2], c[1], c[0], 0] + 0.1


def test_top_k_keeps_the_largest_and_renormalises():
    ref = _grid((40, 12, 12), (1.0, 1.0, 1.0), OBLIQUE)
    body = np.ones((12, 12, 40), bool)
    labels = np.zeros(body.shape, np.uint8)
    bones = [Bone("b0", 1)] + [Bone(f"b{i}", i + 1, parent="b0") for i in range(1, 6)]
    for i in range(6):
        labels[5:7, 5:7, 3 + 6 * i: 5 + 6 * i] = i + 1
    skel = Skeleton(tuple(bones))
    full = compute_weights(_on(ref, labels), _on(ref, body), skel, max_influences=6, factor=1)
    two = compute_weights(_on(ref, labels), _on(ref, body), skel, max_influences=2, factor=1)
    _check_invariants(two, _on(ref, labels), skel)
    assert two.max_influences == 2
    # the two kept bones are the two largest of the full weights, in the same ratio
    np.testing.assert_array_equal(two.indices[..., 0], full.indices[..., 0])
    ratio_full = full.weights[..., 1] / full.weights[..., 0]
    ratio_two = two.weights[..., 1] / two.weights[..., 0]
    np.testing.assert_allclose(ratio_two, ratio_full, atol=1e-5)


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_detached_tissue_missing_bone_and_bone_outside_body(oblique_rod, method):
    """Robustness: a body blob without bone, a skeleton bone without voxels, bone off the mask."""
    labels, body, centre, axis = oblique_rod
    lab = sitk.GetArrayFromImage(labels)
    bmask = sitk.GetArrayFromImage(body)
    bmask[1:4, 1:4, 1:4] = 1  # detached tissue in a corner
    bmask[lab == 7] = 0  # the lower bone sticks out of the body mask
    three = Skeleton((*TWO.bones, Bone("ghost", 11, parent="upper")), source="three bones")
    vw = compute_weights(labels, _on(labels, bmask), three, method=method, factor=1)
    _check_invariants(vw, labels, three)
    ghost = three.names.index("ghost")
    assert not np.any((vw.indices == ghost) & (vw.weights > 0))
    d = dense_weights(vw)
    assert np.all(d[lab == 7, three.names.index("lower")] == 1.0)
    # the detached blob takes the weights of the nearest tissue: the rod's end nearest to it
    corner = np.array(labels.TransformContinuousIndexToPhysicalPoint((2.0, 2.0, 2.0)))
    nearer = "upper" if np.dot(corner - centre, axis) < 0 else "lower"
    assert d[2, 2, 2, three.names.index(nearer)] > 0.5


HAND = Skeleton((Bone("palm", 1), Bone("left", 2, parent="palm"), Bone("right", 3, parent="palm")),
                source="two-finger skeleton")


FINGER_GRID = ((44, 26, 14), (1.0, 0.9, 1.2))
CONTACT_Y = 11.7  # mm along the grid's y axis: where the two fingers' flesh meets
FINGER_Y = {"left": CONTACT_Y - 4.3, "right": CONTACT_Y + 4.3}


def _fingers(web_half_mm: float = 0.0):
    """A palm and two fingers (children of the palm) whose flesh touches along their length, on
    an oblique anisotropic grid, joined from the palm to x = 26 mm by a web of tissue
    ``web_half_mm`` thick on either side of their plane (none for 0): labels, body, the finger
    (1 left, 2 right) whose axis is nearer per voxel (0 off both), and the voxels' x, y and z in
    mm along the grid's axes (the fingers lie along x, their contact at y = CONTACT_Y, z = 0)."""
    ref = _grid(*FINGER_GRID, OBLIQUE)
    local = (grid_points(ref) - np.asarray(ref.GetOrigin())) @ OBLIQUE  # mm along the grid's axes
    x, y, z = local[..., 0], local[..., 1], local[..., 2] - 7.8
    palm = (x < 12.0) & (np.abs(y - CONTACT_Y) < 10.0) & (np.abs(z) < 5.0)
    labels = np.zeros(x.shape, np.uint8)
    labels[(x > 2.0) & (x < 9.0) & (np.abs(y - CONTACT_Y) < 8.0) & (np.abs(z) < 1.5)] = 1
    body = palm | ((x < 26.0) & (np.abs(y - CONTACT_Y) < 4.3) & (np.abs(z) < web_half_mm))
    side = np.zeros(x.shape, np.uint8)
    p = np.stack([x, y, z], -1)
    for label, yc in ((2, FINGER_Y["left"]), (3, FINGER_Y["right"])):  # flesh of radius 4.6: a 0.6 mm overlap
        body |= _segment_distance(p, np.array([10.0, yc, 0.0]), np.array([41.0, yc, 0.0])) < 4.6
        labels[_segment_distance(p, np.array([16.0, yc, 0.0]), np.array([38.0, yc, 0.0])) < 1.6] = label
        side[np.abs(y - yc) < 4.3] = label - 1
    return _on(ref, labels), _on(ref, body), side, x, y, z


@pytest.fixture(scope="module")
def touching_fingers():
    """:func:`_fingers` without a web: labels, body, side, x, y."""
    return _fingers()[:5]


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_touching_fingers_do_not_share_weight_but_each_blends_with_the_palm(touching_fingers, method):
    labels, body, side, x, y = touching_fingers
    lab = sitk.GetArrayFromImage(labels)
    flesh = (sitk.GetArrayFromImage(body) > 0) & (lab == 0)
    # the fingers' flesh far from the palm, up to a voxel from the contact (where either side's
    # voxel may fall in the other finger's region)
    along = flesh & (x > 22.0) & (side > 0) & (np.abs(y - 11.7) > 1.0)
    separate = compute_weights(labels, body, HAND, method=method, factor=1)
    attached = compute_weights(labels, body, HAND, method=method, factor=1, contacts="attached")
    _check_invariants(separate, labels, HAND)
    d = dense_weights(separate)
    other = np.where(side == 1, d[..., 2], d[..., 1])[along]  # the weight of the other finger
    assert other.max() < 0.05, other.max()
    # what the separation removes: across the contact the other finger's weight is large
    d_attached = dense_weights(attached)
    other_attached = np.where(side == 1, d_attached[..., 2], d_attached[..., 1])[along]
    assert other_attached.max() > 0.15, other_attached.max()
    # a finger and the palm share a joint: their flesh still blends at the finger's base
    base = flesh & (x > 10.0) & (x < 16.0)
    for finger in (1, 2):
        mine = base & (side == finger)
        assert np.any((d[..., 0] > 0.25) & (d[..., finger] > 0.25) & mine)


def test_a_web_between_spreading_fingers_stretches_without_tearing():
    """Two fingers joined by a web of tissue 3 mm thick spread apart by 12 degrees each: where the
    web was, between the posed fingers, every output voxel of the volume SSD has a pre-image in
    the body (the weights split at the contact of the default ``contacts: separate``, but
    trilinearly interpolated they still change over a voxel, which the web stretches across).
    The piecewise-rigid baseline tears the web there."""
    from volpipe import deform
    from volpipe.spatial import rigid_matrix

    labels, body, _, x, y, z = _fingers(web_half_mm=1.5)
    direction = np.array(labels.GetDirection()).reshape(3, 3)
    transforms = {"palm": np.eye(4)}
    for name, sign in (("left", -1.0), ("right", 1.0)):  # each about its base, in the fingers' plane
        base = np.asarray(labels.GetOrigin()) + direction @ np.array([12.0, FINGER_Y[name], 7.8])
        transforms[name] = rigid_matrix(rotation_matrix(direction[:, 2], np.radians(sign * 12.0)), np.zeros(3),
                                        center=base)
    web = (x > 13.0) & (x < 25.0) & (np.abs(y - CONTACT_Y) < 1.0) & (np.abs(z) < 0.9)
    assert web.sum() > 30
    tissue = sitk.Cast(body, sitk.sitkFloat32)
    weights = compute_weights(labels, body, HAND, method="harmonic", factor=1)
    ssd = deform.deform_volume(tissue, weights, transforms, body=body, default=-1.0)
    assert np.all(sitk.GetArrayFromImage(ssd.valid)[web] == 1)
    assert sitk.GetArrayFromImage(ssd.image)[web].min() > 0.5
    torn = sitk.GetArrayFromImage(deform.piecewise_rigid(tissue, weights, transforms, default=-1.0).image)[web] < 0.5
    assert torn.mean() > 0.5, torn.mean()


def test_bones_side_by_side_deep_in_the_body_stay_attached():
    """Two children of one bone, a few mm apart inside one thick limb (a radius and an ulna):
    their regions meet deep in the body, not in a contact, so their tissue blends as without
    the separation."""
    ref = _grid((40, 24, 22), (1.0, 0.9, 1.1), OBLIQUE)
    local = (grid_points(ref) - np.asarray(ref.GetOrigin())) @ OBLIQUE
    p = local - np.array([0.0, 10.8, 11.55])
    body = _segment_distance(p, np.array([1.0, 0.0, 0.0]), np.array([39.0, 0.0, 0.0])) < 9.5
    labels = np.zeros(body.shape, np.uint8)
    labels[_segment_distance(p, np.array([3.0, 0.0, 0.0]), np.array([9.0, 0.0, 0.0])) < 3.0] = 1
    for label, y in ((2, -3.0), (3, 3.0)):
        labels[_segment_distance(p, np.array([14.0, y, 0.0]), np.array([37.0, y, 0.0])) < 1.2] = label
    labels, body = _on(ref, labels), _on(ref, body)
    forearm = Skeleton((Bone("upper", 1), Bone("radius", 2, parent="upper"), Bone("ulna", 3, parent="upper")),
                       source="forearm skeleton")
    separate = dense_weights(compute_weights(labels, body, forearm, factor=1))
    attached = dense_weights(compute_weights(labels, body, forearm, factor=1, contacts="attached"))
    np.testing.assert_allclose(separate, attached, atol=1e-6)
    between = (np.abs(p[..., 1]) < 0.8) & (np.abs(p[..., 2]) < 1.5) & (p[..., 0] > 18.0) & (p[..., 0] < 33.0)
    assert np.all(separate[between, 1] > 0.25) and np.all(separate[between, 2] > 0.25)


def test_unknown_contacts_option_is_an_input_error(touching_fingers):
    labels, body, *_ = touching_fingers
    with pytest.raises(InputError, match="contacts"):
        compute_weights(labels, body, HAND, contacts="glued")


@pytest.mark.parametrize("method", ["harmonic", "rbf"])
def test_degenerate_inputs(oblique_rod, method):
    """One bone: weight 1 everywhere; an empty body mask: still valid weights everywhere."""
    labels, body, _, _ = oblique_rod
    lab = sitk.GetArrayFromImage(labels)
    one = Skeleton((Bone("upper", 3),))
    vw = compute_weights(_on(labels, np.where(lab == 3, 3, 0)), body, one, method=method)
    assert np.all(vw.indices == 0)  # every slot names the one bone, so it moves every voxel
    np.testing.assert_allclose(vw.weights.sum(axis=-1), 1.0, atol=1e-6)
    assert np.all(vw.weights[lab == 3, 0] == 1.0) and np.all(vw.weights[lab != 3, 0] < 1.0)  # one-hot: bone
    empty = compute_weights(labels, _on(labels, np.zeros_like(lab)), TWO, method=method)
    _check_invariants(empty, labels, TWO)


def test_dense_weights_of_chosen_bones(rod_weights):
    full = dense_weights(rod_weights)
    assert full.shape == (*rod_weights.shape, 2)
    np.testing.assert_array_equal(dense_weights(rod_weights, bones=["lower"])[..., 0], full[..., 1])
    with pytest.raises(InputError, match="unknown bones"):
        dense_weights(rod_weights, bones=["tail"])


def test_bad_inputs_raise_input_error(oblique_rod):
    labels, body, _, _ = oblique_rod
    with pytest.raises(InputError, match="method"):
        compute_weights(labels, body, TWO, method="heat")
    with pytest.raises(InputError, match="max_influences"):
        compute_weights(labels, body, TWO, max_influences=0)
    with pytest.raises(InputError, match="tolerance"):
        compute_weights(labels, body, TWO, tolerance=-1.0)
    stray = sitk.GetArrayFromImage(labels)
    stray[0, 0, 0] = 9
    with pytest.raises(InputError, match=r"labels \[9\]"):
        compute_weights(_on(labels, stray), body, TWO)
    moved = sitk.Image(body)
    moved.SetOrigin((0.0, 0.0, 0.0))
    with pytest.raises(InputError, match="different grids"):
        compute_weights(labels, moved, TWO)
    with pytest.raises(InputError, match="surface_weights"):
        compute_weights(labels, body, TWO, surface_points=np.zeros((3, 3)), surface_weights=np.ones((3, 5)))
    with pytest.raises(InputError, match="no voxel of any bone"):
        compute_weights(_on(labels, np.zeros_like(stray)), body, TWO)


# ----------------------------------------------------------------------------- the store
@pytest.fixture(scope="module")
def rod_weights(oblique_rod):
    labels, body, _, _ = oblique_rod
    return compute_weights(labels, body, TWO, factor=2)


def test_write_read_round_trip(rod_weights, tmp_path):
    import zarr

    path = write_weights(rod_weights, tmp_path / "weights.zarr", chunks=16)
    back = read_weights(path)
    np.testing.assert_array_equal(back.indices, rod_weights.indices)
    np.testing.assert_array_equal(back.weights, rod_weights.weights)
    assert back.bones == rod_weights.bones and back.geometry == rod_weights.geometry
    group = zarr.open_group(str(path), mode="r")
    assert group.metadata.zarr_format == 3
    attrs = dict(group.attrs)
    assert attrs["space"] == "LPS-mm" and attrs["joints"] == attrs["bones"] == TWO.names
    assert attrs["method"] == "harmonic" and attrs["max_influences"] == 4
    assert group["weights"].chunks == (16, 16, 16, 4)
    assert group["indices"].dtype == np.uint8
    # the float weights in blosc (lz4, byte shuffle), which the chunked SSD decodes fast
    assert [type(c).__name__ for c in group["weights"].compressors] == ["BloscCodec"]
    assert not [p for p in tmp_path.iterdir() if p.name != "weights.zarr"], "temporary left behind"
    # the default chunk edge is clipped to the shape
    default = read_weights(write_weights(rod_weights, tmp_path / "w2.zarr"))
    assert zarr.open_group(str(tmp_path / "w2.zarr"), mode="r")["indices"].chunks == (22, 26, 30, 4)
    np.testing.assert_array_equal(default.weights, rod_weights.weights)


def test_killed_write_leaves_no_store(tmp_path):
    """A writer killed mid-write leaves the destination absent (only a hidden partial store)."""
    dest = tmp_path / "weights.zarr"
    script = textwrap.dedent(f"""
        import numpy as np
        from volpipe.weights import VoxelWeights, write_weights
        shape = (96, 128, 128, 4)
        rng = np.random.default_rng(0)
        w = rng.random(shape, dtype=np.float32)
        w /= w.sum(axis=-1, keepdims=True)
        vw = VoxelWeights(indices=np.zeros(shape, np.uint8), weights=w, bones=["a"],
                          geometry={{"size": [128, 128, 96], "spacing": [1, 1, 1],
                                     "origin": [0, 0, 0], "direction": [1, 0, 0, 0, 1, 0, 0, 0, 1]}})
        print("ready", flush=True)
        write_weights(vw, {str(dest)!r}, chunks=8)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 60
        partial: list[Path] = []
        while time.monotonic() < deadline and proc.poll() is None:
            partial = [p for p in tmp_path.iterdir() if p.name.startswith(".weights.partial-")]
            if partial and (partial[0] / "zarr.json").exists():
                break
            time.sleep(0.002)
        assert proc.poll() is None, "the writer finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert not dest.exists()
    assert partial, "the writer never created its temporary store"
    with pytest.raises(InputError, match="partial"):
        read_weights(partial[0])


def test_unreadable_stores_raise_input_error(rod_weights, tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_weights(tmp_path / "missing.zarr")
    junk = tmp_path / "junk.zarr"
    junk.mkdir()
    (junk / "zarr.json").write_text("{ not json")
    with pytest.raises(InputError, match="junk.zarr"):
        read_weights(junk)
    path = write_weights(rod_weights, tmp_path / "w.zarr")
    meta = json.loads((path / "weights" / "zarr.json").read_text())
    for chunk in (path / "weights").rglob("*"):
        if chunk.is_file() and chunk.name != "zarr.json":
            chunk.unlink()
    assert meta["shape"][-1] == 4
    with pytest.raises(InputError, match=r"w\.zarr.*sum to 1"):
        read_weights(path)
    nan = VoxelWeights(indices=rod_weights.indices, weights=np.full_like(rod_weights.weights, np.nan),
                       bones=rod_weights.bones, geometry=rod_weights.geometry)
    with pytest.raises(InputError, match=r"nan\.zarr.*outside \[0, 1\]"):
        read_weights(write_weights(nan, tmp_path / "nan.zarr"))
    (path / "indices" / "zarr.json").unlink()
    with pytest.raises(InputError, match=r"w\.zarr"):
        read_weights(path)


def test_write_rejects_inconsistent_weights(rod_weights, tmp_path):
    bad = VoxelWeights(indices=rod_weights.indices, weights=rod_weights.weights[..., :2],
                       bones=rod_weights.bones, geometry=rod_weights.geometry)
    with pytest.raises(InputError, match="shape"):
        write_weights(bad, tmp_path / "bad.zarr")
    assert not (tmp_path / "bad.zarr").exists()


# ----------------------------------------------------------------------------- sharpness
def test_sharpen_weights_keeps_the_invariants_and_composes(oblique_rod, rod_weights):
    from volpipe.weights import sharpen_weights

    labels, _, _, _ = oblique_rod
    sharp = sharpen_weights(rod_weights, 2.0)
    _check_invariants(sharp, labels, TWO)
    np.testing.assert_array_equal(sharp.indices, rod_weights.indices)
    assert sharp.sharpness == 2.0 and rod_weights.sharpness == 1.0
    # sharper: the largest weight never drops (below the soft-tissue floor), and rises where the
    # voxel was blended
    top, top0 = sharp.weights[..., 0], rod_weights.weights[..., 0]
    assert np.all(top >= np.minimum(top0, 1.0 - _SOFT_FLOOR) - 1e-6)
    blended = (top0 > 0.55) & (top0 < 0.95)
    assert blended.sum() > 50 and np.all(top[blended] > top0[blended] + 1e-3)
    twice = sharpen_weights(sharpen_weights(rod_weights, 1.5), 2.0)
    np.testing.assert_allclose(twice.weights, sharpen_weights(rod_weights, 3.0).weights, atol=1e-5)
    assert twice.sharpness == 3.0
    np.testing.assert_array_equal(sharpen_weights(rod_weights, 1).weights, rod_weights.weights)
    back = sharpen_weights(twice, 1.0 / twice.sharpness)
    # back where sharpening by 3 had not pushed the second weight down to the soft-tissue floor
    kept = twice.weights[..., 1] > 1.01 * _SOFT_FLOOR
    assert kept.mean() > 0.5
    np.testing.assert_allclose(back.weights[kept], rod_weights.weights[kept], atol=1e-5)
    assert back.sharpness == pytest.approx(1.0)
    for bad in (0, -1.0, float("nan"), "2", True):
        with pytest.raises(InputError, match="sharpness"):
            sharpen_weights(rod_weights, bad)


def _rod_scan_and_pose(oblique_rod, rod_weights, power):
    """The rod's base scan, and its lower bone bent by 45 degrees with weights sharpened by
    ``power`` (the 'scanned' pose), with the bone transforms."""
    from volpipe import deform
    from volpipe.spatial import rigid_matrix
    from volpipe.weights import sharpen_weights

    labels, body, centre, axis = oblique_rod
    pts = grid_points(labels)
    s = (pts - centre) @ axis
    texture = 300 + 60 * np.sin(0.7 * pts[..., 0]) * np.cos(0.5 * pts[..., 1]) + 40 * np.sin(0.6 * pts[..., 2]) + 4 * s
    lab = sitk.GetArrayFromImage(labels)
    inside = sitk.GetArrayFromImage(body) > 0
    base = sitk.GetImageFromArray(np.where(lab > 0, 600.0, np.where(inside, texture, 20.0)).astype(np.float32))
    base.CopyInformation(labels)
    normal = np.cross(axis, [0.0, 0.0, 1.0])
    transforms = {"upper": np.eye(4),
                  "lower": rigid_matrix(rotation_matrix(normal / np.linalg.norm(normal), np.radians(45.0)),
                                        np.zeros(3), center=centre)}
    scan = deform.deform_volume(base, sharpen_weights(rod_weights, power), transforms, body=body).image
    return base, scan, transforms


def test_calibrate_sharpness_recovers_the_power_that_made_the_pose(oblique_rod, rod_weights):
    """A 'scanned' pose made with weights sharpened by 2: the calibration picks 2."""
    from volpipe.weights import SHARPNESS_CANDIDATES, calibrate_sharpness

    body = oblique_rod[1]
    base, scan, transforms = _rod_scan_and_pose(oblique_rod, rod_weights, 2.0)
    best, scores = calibrate_sharpness(base, rod_weights, [(scan, transforms)], body=body)
    assert best == 2.0, scores
    assert set(scores) == set(SHARPNESS_CANDIDATES)  # the largest candidate lost: no search beyond
    assert scores[2.0] > scores[1.0] and scores[2.0] > scores[3.0]
    with pytest.raises(InputError, match="no scanned pose"):
        calibrate_sharpness(base, rod_weights, [], body=body)
    with pytest.raises(InputError, match="no candidate"):
        calibrate_sharpness(base, rod_weights, [(scan, transforms)], body=body, candidates=())


def test_calibrate_sharpness_goes_on_past_the_candidates_while_the_largest_wins(oblique_rod, rod_weights):
    """A pose made with weights sharpened by 3, beyond the largest candidate given (2): the search
    goes on along 1, 1.5, 2, 3, 4, 6, ... to 3, then 4, which scores worse, and stops there; with
    a limit under 3 it stops at 2."""
    from volpipe.weights import calibrate_sharpness

    body = oblique_rod[1]
    base, scan, transforms = _rod_scan_and_pose(oblique_rod, rod_weights, 3.0)
    given = (1.0, 1.5, 2.0)
    best, scores = calibrate_sharpness(base, rod_weights, [(scan, transforms)], body=body, candidates=given)
    assert best == 3.0, scores
    assert set(scores) == {*given, 3.0, 4.0}
    assert scores[3.0] > scores[4.0] and scores[3.0] > scores[2.0] > scores[1.5]
    capped, capped_scores = calibrate_sharpness(base, rod_weights, [(scan, transforms)], body=body,
                                                candidates=given, limit=2.5)
    assert capped == 2.0 and set(capped_scores) == set(given)


def test_sharpness_is_stored(rod_weights, tmp_path):
    from volpipe.weights import sharpen_weights

    path = write_weights(sharpen_weights(rod_weights, 2.5), tmp_path / "w.zarr",
                         extra_attrs={"sharpness_calibration": {"scores": {"1": 0.9, "2.5": 0.95}}})
    assert read_weights(path).sharpness == 2.5
    import zarr

    assert zarr.open_group(str(path), mode="r").attrs["sharpness_calibration"]["scores"]["2.5"] == 0.95


def test_coarse_comparison_grid_covers_the_scan():
    from volpipe.weights import _coarse_reference

    scan = _grid((40, 30, 21), (0.8, 0.7, 1.1), OBLIQUE)
    assert _coarse_reference(scan, 40 * 30 * 21) is scan
    coarse = _coarse_reference(scan, 3000)  # factor 2 leaves 3300 voxels, 3 leaves 980
    assert coarse.GetSize() == (14, 10, 7)
    assert coarse.GetDirection() == pytest.approx(scan.GetDirection())
    assert coarse.GetSpacing() == pytest.approx(tuple(3 * s for s in scan.GetSpacing()))
    # a coarse voxel's centre is the centre of its 3 x 3 x 3 fine voxels
    np.testing.assert_allclose(coarse.TransformIndexToPhysicalPoint((0, 0, 0)),
                               scan.TransformContinuousIndexToPhysicalPoint((1.0, 1.0, 1.0)), atol=1e-9)
