"""Tests of volpipe.skinning (weight fit, LBS / DQS, file readers) and volpipe.handmodel."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from volpipe.io import InputError
from volpipe.skinning import (
    dual_quaternion_skinning,
    fit_weights,
    identical_bone_groups,
    lbs,
    model_from_gltf,
    model_from_libigl,
    read_dmat,
    read_obj,
    reconstruction_rmse,
    reorder_weights,
)
from volpipe.spatial import rigid_matrix, rotation_matrix

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _random_rig(rng: np.random.Generator, n_v: int, n_j: int, n_k: int, k_nz: int, *,
                scale: float = 1.0, offset: float = 0.0):
    """Random rest points, sparse weights (k_nz per vertex) and random rigid poses."""
    v = rng.normal(size=(n_v, 3)) * 30.0 * scale + offset
    w = np.zeros((n_v, n_j))
    for i in range(n_v):
        idx = rng.choice(n_j, size=k_nz, replace=False)
        w[i, idx] = rng.dirichlet(np.ones(k_nz))
    t = np.zeros((n_k, n_j, 4, 4))
    for k in range(n_k):
        for j in range(n_j):
            r = rotation_matrix(rng.normal(size=3), rng.uniform(0.1, 1.2))
            t[k, j] = rigid_matrix(r, rng.normal(size=3) * 20.0 * scale, center=v.mean(axis=0))
    return v, w, t, lbs(v, w, t)


# ----------------------------------------------------------------------------- fit_weights
def test_fit_recovers_sparse_weights_exactly():
    rng = np.random.default_rng(0)
    v, w, t, p = _random_rig(rng, 300, 8, 12, 3)
    fit = fit_weights(v, p, t, max_influences=4)
    assert np.abs(fit - w).max() < 1e-6
    assert reconstruction_rmse(v, fit, t, p) < 1e-6 * np.abs(v).max()


def test_fit_is_invariant_to_coordinate_scale_and_offset():
    rng = np.random.default_rng(1)
    v, w, t, p = _random_rig(rng, 120, 6, 10, 2, scale=1e3, offset=1e5)
    fit = fit_weights(v, p, t, max_influences=4)
    assert np.abs(fit - w).max() < 1e-5


def test_fit_respects_influence_limit_and_constraints():
    rng = np.random.default_rng(2)
    v, w, t, p = _random_rig(rng, 150, 8, 10, 6)
    fit = fit_weights(v, p, t, max_influences=2)
    assert np.all(fit >= 0)
    assert np.allclose(fit.sum(axis=1), 1.0)
    assert (np.count_nonzero(fit, axis=1) <= 2).all()
    # least squares: no worse, vertex by vertex, than the true weights cut to their two heaviest
    # bones; trying more candidate sets never hurts
    top = np.argsort(-w, axis=1)[:, :2]
    cut = np.zeros_like(w)
    np.put_along_axis(cut, top, np.take_along_axis(w, top, axis=1), axis=1)
    cut /= cut.sum(axis=1, keepdims=True)

    def sq_err(weights):
        return (np.linalg.norm(lbs(v, weights, t) - p, axis=-1) ** 2).sum(axis=0)

    assert np.all(sq_err(fit) <= sq_err(cut) * (1 + 1e-6))
    greedy = fit_weights(v, p, t, max_influences=2, candidates=0)
    assert np.all(sq_err(fit) <= sq_err(greedy) * (1 + 1e-9))


def test_fit_with_noisy_poses_stays_valid_and_denoises():
    rng = np.random.default_rng(6)
    v, w, t, p = _random_rig(rng, 200, 8, 12, 3)
    sigma = 0.5
    noisy = p + rng.normal(scale=sigma, size=p.shape)
    fit = fit_weights(v, noisy, t, max_influences=4)
    assert np.all(fit >= 0) and np.allclose(fit.sum(axis=1), 1.0)
    assert (np.count_nonzero(fit, axis=1) <= 4).all()
    # a few weights per vertex against 36 noisy coordinates: the fit is closer to the clean
    # poses than the noisy data are
    clean_rmse = reconstruction_rmse(v, fit, t, p)
    assert clean_rmse <= 0.6 * sigma * np.sqrt(3)


def test_identical_bones_are_grouped_and_their_sum_recovered():
    rng = np.random.default_rng(3)
    v, w, t, _ = _random_rig(rng, 100, 6, 8, 3)
    t[:, 4] = t[:, 1]  # bones 1 and 4 move together in every pose
    p = lbs(v, w, t)
    groups = identical_bone_groups(t)
    assert [1, 4] in groups and sum(len(g) for g in groups) == 6
    fit = fit_weights(v, p, t)
    assert np.all(fit[:, 4] == 0)
    summed = w.copy()
    summed[:, 1] += summed[:, 4]
    summed[:, 4] = 0
    assert np.abs(fit - summed).max() < 1e-6


def test_fit_rejects_bad_shapes():
    rng = np.random.default_rng(4)
    v, _, t, p = _random_rig(rng, 10, 3, 4, 2)
    with pytest.raises(InputError, match="posed_vertices"):
        fit_weights(v, p[:, :5], t)
    with pytest.raises(InputError, match="bone_transforms"):
        fit_weights(v, p, t[:, :, :3])
    bad = p.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fit_weights(v, bad, t)


def test_reorder_weights():
    w = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    out = reorder_weights(w, ["a", "b", "c"], ["c", "a", "b"])
    assert np.array_equal(out, w[:, [2, 0, 1]])
    part = reorder_weights(w, ["a", "b", "c"], ["b", "c"])
    assert np.allclose(part, [[0.375, 0.625], [0.0, 0.0]])
    with pytest.raises(InputError, match="thumb"):
        reorder_weights(w, ["a", "b", "c"], ["a", "thumb"], source="hand model")


# ----------------------------------------------------------------------------- deformers
def test_lbs_single_bone_is_its_transform():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(20, 3))
    m = rigid_matrix(rotation_matrix([1, 2, 3], 0.7), [4.0, -1.0, 2.0])
    out = lbs(v, np.ones((20, 1)), m[None])
    assert np.allclose(out, v @ m[:3, :3].T + m[:3, 3])
    assert np.allclose(dual_quaternion_skinning(v, np.ones((20, 1)), m[None]), out)


def test_dqs_blends_rotations_without_shrinking():
    # two bones rotating about the same axis by 0 and 120 degrees, weights 1/2: DQS rotates by
    # 60 degrees (distance to the axis kept); LBS shrinks the point toward the axis
    v = np.array([[10.0, 0.0, 5.0]])
    axis = np.array([0.0, 0.0, 1.0])
    t = np.stack([np.eye(4), rigid_matrix(rotation_matrix(axis, np.radians(120)), np.zeros(3))])
    w = np.array([[0.5, 0.5]])
    d = dual_quaternion_skinning(v, w, t)[0]
    assert np.isclose(np.hypot(d[0], d[1]), 10.0) and np.isclose(d[2], 5.0)
    assert np.isclose(np.degrees(np.arctan2(d[1], d[0])), 60.0)
    assert np.hypot(*lbs(v, w, t)[0, :2]) < 9.0


# ----------------------------------------------------------------------------- files
def test_read_dmat_text_and_binary(tmp_path):
    m = np.arange(12, dtype=float).reshape(4, 3) / 7.0
    text = tmp_path / "m.dmat"
    text.write_text("3 4\n" + "\n".join(repr(float(x)) for x in m.T.ravel()) + "\n")
    binary = tmp_path / "b.dmat"
    binary.write_bytes(b"0 0\n3 4\n" + m.T.astype("<f8").tobytes())
    assert np.array_equal(read_dmat(text), m)
    assert np.array_equal(read_dmat(binary), m)
    short = tmp_path / "short.dmat"
    short.write_bytes(b"0 0\n3 4\n" + m.T.astype("<f8").tobytes()[:40])
    with pytest.raises(InputError, match="short.dmat"):
        read_dmat(short)


def test_read_obj_polygons_and_relative_indices(tmp_path):
    obj = tmp_path / "quad.obj"
    obj.write_text("# a quad and a triangle\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                   "vn 0 0 1\nf 1//1 2//1 3//1 4//1\nf -4 -2 -1\n")
    v, f = read_obj(obj)
    assert v.shape == (4, 3)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nf 1 2 x\n")
    with pytest.raises(InputError, match="bad.obj"):
        read_obj(bad)


def _write_tiny_gltf(path: Path, interpolation: str = "LINEAR") -> dict:
    """A two-joint rig (root at the origin, child at y=1) with one rotation animation."""
    import pygltflib as g

    pos = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 2, 0]], dtype="<f4")
    idx = np.array([0, 1, 2, 1, 3, 2], dtype="<u2")
    joints = np.array([[0, 1, 0, 0]] * 4, dtype="u1")
    weights = np.array([[1, 0, 0, 0], [0.5, 0.5, 0, 0], [0, 1, 0, 0], [0.25, 0.75, 0, 0]], dtype="<f4")
    ibm = np.stack([np.eye(4), np.eye(4)]).astype("<f4")
    ibm[1, 3, 1] = -1.0  # column-major storage of translation (0, -1, 0)
    times = np.array([0.0, 1.0], dtype="<f4")
    half = np.radians(90) / 2
    rots = np.array([[0, 0, 0, 1], [0, 0, np.sin(half), np.cos(half)]], dtype="<f4")  # xyzw
    if interpolation == "CUBICSPLINE":  # (in-tangent, value, out-tangent) per key, tangents 0
        zero = np.zeros(4, dtype="<f4")
        rots = np.array([zero, rots[0], zero, zero, rots[1], zero], dtype="<f4")
    blobs = [pos, idx, joints, weights, ibm, times, rots]
    data, views, offset = b"", [], 0
    for b in blobs:
        raw = b.tobytes()
        pad = (-len(raw)) % 4
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(raw)))
        data += raw + b"\0" * pad
        offset += len(raw) + pad
    acc = [
        g.Accessor(bufferView=0, componentType=5126, count=4, type="VEC3", max=[1, 2, 0], min=[0, 0, 0]),
        g.Accessor(bufferView=1, componentType=5123, count=6, type="SCALAR"),
        g.Accessor(bufferView=2, componentType=5121, count=4, type="VEC4"),
        g.Accessor(bufferView=3, componentType=5126, count=4, type="VEC4"),
        g.Accessor(bufferView=4, componentType=5126, count=2, type="MAT4"),
        g.Accessor(bufferView=5, componentType=5126, count=2, type="SCALAR", max=[1.0], min=[0.0]),
        g.Accessor(bufferView=6, componentType=5126, count=len(rots), type="VEC4"),
    ]
    doc = g.GLTF2(
        scene=0,
        scenes=[g.Scene(nodes=[0, 2])],
        nodes=[g.Node(name="root", children=[1]), g.Node(name="tip", translation=[0, 1, 0]),
               g.Node(name="mesh", mesh=0, skin=0)],
        meshes=[g.Mesh(primitives=[g.Primitive(attributes=g.Attributes(
            POSITION=0, JOINTS_0=2, WEIGHTS_0=3), indices=1)])],
        skins=[g.Skin(joints=[0, 1], inverseBindMatrices=4)],
        animations=[g.Animation(channels=[g.AnimationChannel(
            sampler=0, target=g.AnimationChannelTarget(node=1, path="rotation"))],
            samplers=[g.AnimationSampler(input=5, output=6, interpolation=interpolation)])],
        accessors=acc,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(data))],
    )
    doc.set_binary_blob(data)
    doc.save_binary(str(path))
    return {"pos": pos.astype(float), "weights": weights.astype(float)}


def _expected_angle(interpolation: str, u: float) -> float:
    """Rotation angle (rad) of the tiny rig's tip at normalised time u."""
    full = np.radians(90)
    if interpolation == "LINEAR":  # slerp: uniform in angle
        return full * u
    if interpolation == "STEP":
        return full * float(u >= 1.0)
    s = 3 * u**2 - 2 * u**3  # Hermite with zero tangents, then normalised
    return 2 * np.arctan2(s * np.sin(full / 2), (1 - s) + s * np.cos(full / 2))


@pytest.mark.parametrize("interpolation", ["LINEAR", "STEP", "CUBICSPLINE"])
def test_gltf_rig_poses_match_hand_computed(tmp_path, interpolation):
    path = tmp_path / "rig.glb"
    truth = _write_tiny_gltf(path, interpolation)
    model = model_from_gltf(path, frames=5)
    assert model.bone_names == ("root", "tip") and model.parents == (-1, 0)
    assert np.allclose(model.true_weights, truth["weights"][:, :2])
    assert model.n_poses == 5
    for k, time in enumerate(np.linspace(0.0, 1.0, 5)):
        angle = _expected_angle(interpolation, time)
        tip = rigid_matrix(rotation_matrix([0, 0, 1], angle), np.zeros(3), center=[0, 1, 0])
        expected = lbs(truth["pos"], truth["weights"][:, :2], np.stack([np.eye(4), tip]))
        assert np.allclose(model.posed_vertices[k], expected, atol=1e-5)


def test_gltf_keyframe_times(tmp_path):
    path = tmp_path / "rig.glb"
    truth = _write_tiny_gltf(path, "LINEAR")
    model = model_from_gltf(path, frames=30, times="keyframes")
    assert model.n_poses == 2  # the two keyframes themselves
    tip = rigid_matrix(rotation_matrix([0, 0, 1], np.radians(90)), np.zeros(3), center=[0, 1, 0])
    expected = lbs(truth["pos"], truth["weights"][:, :2], np.stack([np.eye(4), tip]))
    assert np.allclose(model.posed_vertices[1], expected, atol=1e-5)
    with pytest.raises(InputError, match="times"):
        model_from_gltf(path, times="every")


def test_gltf_errors_name_the_file(tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"glTF" + struct.pack("<II", 2, 10))
    with pytest.raises(InputError, match="broken.glb"):
        model_from_gltf(bad)


# ----------------------------------------------------------------------------- real data
@pytest.mark.skipif(not (DATA / "libigl-tutorial" / "elephant.obj").exists(), reason="no data")
def test_elephant_weights_and_reconstruction():
    d = DATA / "libigl-tutorial"
    m = model_from_libigl(d / "elephant.obj", d / "elephant-weights.dmat", d / "elephant-anim.dmat",
                          frames=25)
    diag = m.diagonal
    # the elephant's weights are dense (up to 23 bones a vertex): fit without an influence limit
    fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms, max_influences=None)
    groups = identical_bone_groups(m.pose_transforms)
    assert any(len(g) > 1 for g in groups)  # some bones move together in the whole animation
    for g in groups:
        assert np.abs(fit[:, g].sum(axis=1) - m.true_weights[:, g].sum(axis=1)).max() <= 0.01
    assert reconstruction_rmse(m.rest_vertices, fit, m.pose_transforms, m.posed_vertices) <= 1e-3 * diag
    # with 4 influences (on every 4th vertex, for time) the poses are still reproduced
    sub = slice(None, None, 4)
    fit4 = fit_weights(m.rest_vertices[sub], m.posed_vertices[:, sub], m.pose_transforms,
                       max_influences=4)
    assert (np.count_nonzero(fit4, axis=1) <= 4).all()
    assert reconstruction_rmse(m.rest_vertices[sub], fit4, m.pose_transforms,
                               m.posed_vertices[:, sub]) <= 1e-3 * diag


@pytest.mark.skipif(not (DATA / "khronos-fox" / "Fox.glb").exists(), reason="no data")
def test_fox_reconstruction():
    m = model_from_gltf(DATA / "khronos-fox" / "Fox.glb", frames=30)
    assert m.n_bones == 24 and m.n_vertices == 1728 and m.n_poses >= 25
    fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms)
    assert reconstruction_rmse(m.rest_vertices, fit, m.pose_transforms, m.posed_vertices,
                               relative=True) <= 1e-3


# ----------------------------------------------------------------------------- hand model
def test_builtin_hand_model():
    from volpipe.handmodel import builtin_hand_model

    m = builtin_hand_model()
    fingers = ("index", "middle", "ring")
    assert set(m.bone_names) == {"palm"} | {f"{f}_{p}" for f in fingers
                                             for p in ("proximal", "middle", "distal")}
    assert m.parents[m.bone_names.index("palm")] == -1
    assert {f"{f}_{j}" for f in fingers for j in ("mcp", "pip", "dip")} <= set(m.joint_names)
    assert 2000 <= m.n_vertices <= 8000 and m.n_poses >= 25
    # closed, consistently oriented surface: every directed edge once, its reverse once
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    assert len(np.unique(e, axis=0)) == len(e)
    assert {tuple(x) for x in e} == {tuple(x) for x in e[:, ::-1]}
    tri = m.rest_vertices[m.faces]
    assert np.einsum("fc,fc->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() > 0
    # true weights are valid; poses are not LBS of them; an LBS fit approximates them well
    assert np.allclose(m.true_weights.sum(axis=1), 1.0) and (m.true_weights >= 0).all()
    lbs_true = reconstruction_rmse(m.rest_vertices, m.true_weights, m.pose_transforms,
                                   m.posed_vertices, relative=True)
    assert lbs_true > 1e-4
    fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms)
    rel = reconstruction_rmse(m.rest_vertices, fit, m.pose_transforms, m.posed_vertices,
                              relative=True)
    assert rel <= lbs_true and rel < 5e-3
    assert {f"{f}_tip" for f in fingers} <= set(m.landmarks)


def test_hand_poser_recovers_joint_angles():
    from volpipe.handmodel import FINGERS, HandPoser, builtin_hand_model, pose_hand

    m = builtin_hand_model(n_poses=25)
    poser = HandPoser(m)
    rng = np.random.default_rng(7)
    truth = {}
    for f in FINGERS:
        pip = float(rng.uniform(10, 70))
        truth[f"{f}_mcp"] = (float(rng.uniform(0, 60)), float(rng.uniform(-10, 10)))
        truth[f"{f}_pip"], truth[f"{f}_dip"] = pip, 2.0 / 3.0 * pip
    t = pose_hand(poser.geometry, truth)
    verts, landmarks = poser(poser.landmarks_at(t))
    for joint, value in truth.items():
        got = poser.angles_deg[joint]
        assert np.allclose(np.atleast_1d(got), np.atleast_1d(value), atol=4.0), joint
    assert np.abs(verts - dual_quaternion_skinning(m.rest_vertices, m.true_weights, t)).max() < 0.05 * m.diagonal
    assert set(landmarks) == set(m.landmarks)
