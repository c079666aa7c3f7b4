"""Tests of volpipe.align: landmark TPS + skin projection, and automatic landmarks."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.align import (
    align_model,
    match_landmarks,
    model_surface_weights,
    propose_landmarks,
    scan_landmarks,
    skin_surface,
    surface_distances,
)
from volpipe.handmodel import builtin_hand_model, hand_geometry, hand_signed_distance
from volpipe.io import InputError, write_markups
from volpipe.spatial import grid_points, index_to_physical_matrix, rotation_matrix

# a known smooth warp: affine (rotation, anisotropic scale to about phantom size, shift)
# composed with a bend along the fingers
_A = rotation_matrix([1.0, 2.0, 3.0], 0.6) @ np.diag([0.35, 0.4, 0.45])
_T = np.array([12.0, -30.0, 41.0])


def _bend(p: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros(len(p)), 4e-4 * p[:, 0] ** 2, 6.0 * np.sin(p[:, 0] / 40.0)], axis=1)


def _phi(p: np.ndarray) -> np.ndarray:
    p = np.atleast_2d(p)
    return (p + _bend(p)) @ _A.T + _T


def _phi_inv(x: np.ndarray) -> np.ndarray:
    q = np.linalg.solve(_A, (x - _T).T).T
    p = q.copy()
    for _ in range(30):
        p = q - _bend(p)
    return p


@pytest.fixture(scope="module")
def model():
    return builtin_hand_model(n_poses=2)


def _grid_around(model, size: tuple[int, int, int]) -> sitk.Image:
    """An oblique, anisotropic uint8 grid of ``size`` (x, y, z) centred on the warped model."""
    img = sitk.Image(*size, sitk.sitkUInt8)
    img.SetSpacing((0.9, 1.0, 1.3))
    img.SetDirection(tuple(rotation_matrix([0.3, -0.2, 1.0], 0.5).ravel()))
    centre = _phi(model.rest_vertices).mean(axis=0)
    m = index_to_physical_matrix(img)
    img.SetOrigin(tuple(centre - m[:3, :3] @ (np.array(img.GetSize()) / 2.0)))
    return img


@pytest.fixture(scope="module")
def scan(model):
    """Body mask of the warped hand on an oblique, anisotropic grid with a non-zero origin."""
    img = _grid_around(model, (80, 56, 40))
    pts = grid_points(img).reshape(-1, 3)
    inside = hand_signed_distance(hand_geometry(), _phi_inv(pts)) < 0
    mask = sitk.GetImageFromArray(inside.reshape(40, 56, 80).astype(np.uint8))
    mask.CopyInformation(img)
    return mask


def test_align_recovers_a_known_warp(model, scan):
    scan_landmarks = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks, scan)
    voxel = min(scan.GetSpacing())
    assert result.mean_distance_voxels < 1e-6 and result.max_distance_mm < 1e-6
    assert result.landmark_residual_mm < voxel  # the default TPS smooths a little
    truth = _phi(model.rest_vertices)
    err = np.linalg.norm(result.vertices - truth, axis=1)
    assert err.mean() <= 1.0 * voxel and np.percentile(err, 99) <= 3.0 * voxel
    # the mesh stays regular: triangles keep their orientation, none collapses
    def normals(v):
        t = v[model.faces]
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])

    n_true, n_out = normals(truth), normals(result.vertices)
    cos = np.einsum("fc,fc->f", n_true, n_out) / (
        np.linalg.norm(n_true, axis=1) * np.linalg.norm(n_out, axis=1))
    assert np.mean(cos > 0) >= 0.99
    area_ratio = np.linalg.norm(n_out, axis=1) / np.linalg.norm(n_true, axis=1)
    assert np.percentile(area_ratio, 1) > 0.1
    assert result.flipped_fraction <= 0.01
    # an inside-out model is reported as such
    inverted = align_model(model.rest_vertices, model.faces[:, ::-1], model.landmarks,
                           scan_landmarks, scan)
    assert inverted.flipped_fraction >= 0.9


def test_imprecise_landmarks(model, scan):
    # landmarks clicked 1.5 mm off (a ~70 mm hand): the result still lies on the skin, in
    # correspondence and without folds
    rng = np.random.default_rng(11)
    noisy = {k: _phi(v)[0] + rng.normal(scale=1.5, size=3) for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, noisy, scan)
    voxel = min(scan.GetSpacing())
    err = np.linalg.norm(result.vertices - _phi(model.rest_vertices), axis=1)
    assert err.mean() <= 2.0 * voxel
    assert result.flipped_fraction <= 0.02 and result.mean_distance_voxels < 1e-6


def test_normal_projection(model, scan):
    scan_landmarks = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks, scan,
                         projection="normal")
    voxel = min(scan.GetSpacing())
    assert result.mean_distance_voxels < 0.01 and result.flipped_fraction <= 0.01
    err = np.linalg.norm(result.vertices - _phi(model.rest_vertices), axis=1)
    assert err.mean() <= 1.0 * voxel
    with pytest.raises(InputError, match="projection"):
        align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks, scan,
                    projection="radial")


def test_mirrored_scan_keeps_the_mesh_outward(model, scan):
    # a left hand: the scan mirrored through a plane (the mask re-sampled on the same grid)
    mirror = np.diag([1.0, -1.0, 1.0])
    centre = _phi(model.rest_vertices).mean(axis=0)
    pts = grid_points(scan).reshape(-1, 3)
    back = (pts - centre) @ mirror + centre
    inside = hand_signed_distance(hand_geometry(), _phi_inv(back)) < 0
    mask = sitk.GetImageFromArray(inside.reshape(sitk.GetArrayViewFromImage(scan).shape).astype(np.uint8))
    mask.CopyInformation(scan)
    scan_landmarks = {k: ((_phi(v) - centre) @ mirror + centre)[0] for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks, mask)
    assert result.flipped_fraction <= 0.01
    truth = (_phi(model.rest_vertices) - centre) @ mirror + centre
    assert np.linalg.norm(result.vertices - truth, axis=1).mean() <= min(scan.GetSpacing())
    # proposed landmarks on the left hand (back direction from the finger order): the map to
    # the right-hand model does not mirror, and the result still covers the skin, outward
    geo = hand_geometry()

    def left(p):
        return (_phi(p) - centre) @ mirror + centre

    summaries = {n: {"ends": left(seg)} for n, seg in zip(geo.bone_names, geo.segments, strict=True)}
    summaries["palm"]["obb"] = {"center": left(np.array([-25.0, 0.0, 0.0]))[0]}
    proposed = propose_landmarks(summaries, {}, mask)
    auto = align_model(model.rest_vertices, model.faces, model.landmarks, proposed, mask)
    assert auto.flipped_fraction <= 0.02
    skin_v, _ = skin_surface(mask)
    cover, _ = surface_distances(skin_v[::4], mask, surface=(auto.vertices, auto.faces))
    assert np.percentile(cover, 95) <= 2.0 * max(scan.GetSpacing())


def test_model_surface_weights(model, scan):
    scan_landmarks = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    order = ["palm", "ring_distal", "index_proximal"]
    points, weights, result = model_surface_weights(model, scan_landmarks, scan, order)
    assert points.shape == (model.n_vertices, 3) and weights.shape == (model.n_vertices, 3)
    assert np.allclose(weights.sum(axis=1)[weights.sum(axis=1) > 0], 1.0)
    # the ring fingertip vertices carry the ring distal weight, the palm's the palm weight
    tip = np.argmin(np.linalg.norm(model.rest_vertices - model.landmarks["ring_tip"], axis=1))
    back = np.argmin(np.linalg.norm(model.rest_vertices - model.landmarks["palm_dorsal"], axis=1))
    assert weights[tip, 1] > 0.9 and weights[back, 0] > 0.9
    assert result.mean_distance_voxels < 1e-6
    with pytest.raises(InputError, match="thumb_distal"):
        model_surface_weights(model, scan_landmarks, scan, ["palm", "thumb_distal"])


def test_tps_alone_interpolates_landmarks(model, scan):
    scan_landmarks = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks, scan,
                         project=False, tps_smoothing=0.0)
    assert result.landmark_residual_mm < 1e-6
    assert result.mean_distance_mm == pytest.approx(result.tps_mean_distance_mm)
    assert result.mean_distance_mm > 0.05  # the TPS alone does not lie on the skin


def test_skin_surface_is_in_physical_space(scan, model):
    verts, _ = skin_surface(scan)
    # the iso-surface of the mask lies on the warped model surface (partial voxels aside)
    mm, vox = surface_distances(verts, scan, surface=(_phi(model.rest_vertices), model.faces))
    assert np.median(mm) < 0.5 * min(scan.GetSpacing())


def test_forearm_beyond_the_model_does_not_pull_it(model):
    # the scan goes on past the model's wrist (a forearm, radius 12 mm in the model frame)
    img = _grid_around(model, (110, 64, 44))
    q = _phi_inv(grid_points(img).reshape(-1, 3))
    along = np.clip(q[:, 0], -130.0, -45.0)
    arm = np.linalg.norm(q - np.stack([along, 0 * along, 0 * along], axis=1), axis=1) - 12.0
    inside = np.minimum(hand_signed_distance(hand_geometry(), q), arm) < 0
    mask = sitk.GetImageFromArray(inside.reshape(44, 64, 110).astype(np.uint8))
    mask.CopyInformation(img)
    lm = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    result = align_model(model.rest_vertices, model.faces, model.landmarks, lm, mask)
    err = np.linalg.norm(result.vertices - _phi(model.rest_vertices), axis=1)
    assert err.mean() <= 1.0 * min(img.GetSpacing()) and result.flipped_fraction <= 0.02


def test_stray_blob_is_not_skin(model, scan):
    arr = sitk.GetArrayFromImage(scan).copy()
    arr[:3, :3, :3] = 1  # a speck in a corner, away from the hand
    assert not sitk.GetArrayViewFromImage(scan)[:3, :3, :3].any()
    noisy = sitk.GetImageFromArray(arr)
    noisy.CopyInformation(scan)
    clean_v, _ = skin_surface(scan)
    v, _ = skin_surface(noisy)
    assert len(v) == len(clean_v) and np.allclose(v, clean_v)


def test_propose_landmarks_from_bone_geometry(model, scan):
    geo = hand_geometry()
    summaries = {}
    for name, seg in zip(geo.bone_names, geo.segments, strict=True):
        ends = _phi(seg)
        summaries[name] = {"ends": ends, "obb": {"center": ends.mean(axis=0)}}
    summaries["palm"]["obb"]["center"] = _phi(np.array([-25.0, 0.0, 0.0]))[0]
    joints = {"joints": [{"name": name, "center": _phi(c)[0].tolist()}
                         for name, c in zip(geo.joint_names, geo.joint_centres, strict=True) if name]}
    proposed = propose_landmarks(summaries, joints, scan)
    expected = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    assert set(proposed) == set(expected)
    err = np.array([np.linalg.norm(proposed[k] - expected[k]) for k in expected])
    # rays bend under the warp: agreement within a couple of voxels, and on the skin
    assert np.median(err) <= 1.5 * max(scan.GetSpacing()) and err.max() <= 6.0
    mm, _ = surface_distances(np.array(list(proposed.values())), scan)
    assert mm.max() < 1e-6


def test_user_landmarks_take_precedence(tmp_path, model, scan):
    geo = hand_geometry()
    summaries = {n: {"ends": _phi(seg)} for n, seg in zip(geo.bone_names, geo.segments, strict=True)}
    summaries["palm"]["obb"] = {"center": _phi(np.array([-25.0, 0.0, 0.0]))[0]}
    user = tmp_path / "subject.mrk.json"
    write_markups({"index_tip": [1.0, 2.0, 3.0], "extra": [4.0, 5.0, 6.0]}, user)
    merged = scan_landmarks(scan, landmarks_file=user, summaries=summaries)
    assert np.allclose(merged["index_tip"], [1.0, 2.0, 3.0]) and "extra" in merged
    assert "middle_tip" in merged and "ring_knuckle" in merged  # proposals fill the rest
    only = scan_landmarks(scan, landmarks_file=user, summaries=summaries, fill=False)
    assert set(only) == {"index_tip", "extra"}
    with pytest.raises(InputError, match="landmarks file or bone summaries"):
        scan_landmarks(scan)


def test_too_few_matching_landmarks_names_both_files(tmp_path, model, scan):
    a, b = tmp_path / "model.mrk.json", tmp_path / "subject.mrk.json"
    write_markups({k: v for k, v in list(model.landmarks.items())[:5]}, a)
    write_markups({"index_tip": [0, 0, 0], "wrist": [1, 0, 0], "elbow": [2, 0, 0]}, b)
    with pytest.raises(InputError, match=r"model\.mrk\.json.*subject\.mrk\.json"):
        align_model(model.rest_vertices, model.faces, a, b, scan)
    names, mp, sp = match_landmarks(a, a)
    assert len(names) == 5 and np.array_equal(mp, sp)


def test_coplanar_landmarks_are_refused(model, scan):
    flat = {f"p{i}": np.array([np.cos(i), np.sin(i), 0.0]) * 20 for i in range(6)}
    with pytest.raises(InputError, match="plane"):
        align_model(model.rest_vertices, model.faces, flat, flat, scan)


def test_empty_mask_is_refused(model, scan):
    empty = sitk.Image(scan.GetSize(), sitk.sitkUInt8)
    empty.CopyInformation(scan)
    lm = {k: _phi(v)[0] for k, v in model.landmarks.items()}
    with pytest.raises(InputError, match="empty"):
        align_model(model.rest_vertices, model.faces, model.landmarks, lm, empty)


def test_align_to_the_phantom(model):
    phantom = pytest.importorskip("volpipe.phantom")
    segment = pytest.importorskip("volpipe.segment")
    ph = phantom.make_phantom("small", n_poses=2)
    base = ph.base_pose
    body = segment.body_mask(ph.images[base])
    result = align_model(model.rest_vertices, model.faces, model.landmarks, ph.landmarks, body)
    assert len(result.landmark_names) >= 10
    # judged against the phantom's true body surface, not the estimated one aligned to
    mm, vox = surface_distances(result.vertices, ph.body[base])
    assert vox.mean() <= 1.0 and result.flipped_fraction <= 0.02
    # and the aligned surface covers the true skin (no finger left out)
    true_v, _ = skin_surface(ph.body[base])
    back, _ = surface_distances(true_v[::5], ph.body[base], surface=(result.vertices, result.faces))
    assert np.percentile(back, 95) <= 2.0 * max(ph.body[base].GetSpacing())
