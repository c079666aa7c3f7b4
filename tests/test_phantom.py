"""Tests of the synthetic MRI hand phantom (small preset, built once per module)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from volpipe.io import SPACE, InputError, read_image, read_json, read_markups, same_geometry
from volpipe.phantom import PRESETS, Phantom, main, make_phantom, write_phantom
from volpipe.skeleton import read_skeleton
from volpipe.spatial import (
    invert_rigid,
    physical_to_continuous_index,
    rotation_angle_deg,
    rotation_matrix,
    sitk_from_matrix,
    voxel_points,
)

MIN_BONE_VOXELS = 100  # every bone of the small preset, in every pose


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return make_phantom("small", seed=0, n_poses=5)


@pytest.fixture(scope="module")
def clean() -> tuple[Phantom, Phantom]:
    """Noise-free phantoms of another seed, without and with the bias field."""
    return (make_phantom("small", seed=2, n_poses=2, snr=None, bias=0.0),
            make_phantom("small", seed=2, n_poses=2, snr=None, bias=0.15))


def _array(image: sitk.Image) -> np.ndarray:
    return sitk.GetArrayFromImage(image)


def _lookup(image: sitk.Image, array: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Nearest-voxel values of ``array`` (the array of ``image``) at physical points (N, 3)."""
    idx = np.rint(physical_to_continuous_index(image, points)).astype(int)
    size = np.array(image.GetSize())
    assert np.all((idx >= 0) & (idx < size)), "point outside the grid"
    return array[idx[:, 2], idx[:, 1], idx[:, 0]]


# ----------------------------------------------------------------------------- geometry
def test_grid_geometry(phantom: Phantom) -> None:
    assert list(phantom.images) == [f"pose{k}" for k in range(5)]
    assert phantom.base_pose == "pose0"
    ref = phantom.images["pose0"]
    assert ref.GetSize() == PRESETS["small"] == (96, 96, 64)
    assert ref.GetPixelID() == sitk.sitkFloat32
    assert np.allclose(ref.GetSpacing(), (0.78, 0.78, 1.0))
    d = np.array(ref.GetDirection()).reshape(3, 3)
    assert np.allclose(d.T @ d, np.eye(3), atol=1e-9)
    assert np.linalg.det(d) == pytest.approx(1.0)
    assert rotation_angle_deg(d) > 10.0  # oblique
    assert np.count_nonzero(np.abs(d - np.eye(3)) > 0.05) >= 4  # about more than one axis
    assert np.linalg.norm(ref.GetOrigin()) > 10.0
    for pose in phantom.images:
        for image in (phantom.images[pose], phantom.labels[pose], phantom.body[pose]):
            assert same_geometry(image, ref)
        assert phantom.labels[pose].GetPixelID() == sitk.sitkUInt8
        assert phantom.body[pose].GetPixelID() == sitk.sitkUInt8


def test_hand_inside_field_of_view_with_margin(phantom: Phantom) -> None:
    for pose, image in phantom.body.items():
        body = _array(image) > 0
        # distance (mm) of every body voxel centre to the outside of the grid
        outside = np.pad(np.zeros_like(body), 1, constant_values=True)
        dist = ndimage.distance_transform_edt(~outside, sampling=(1.0, 0.78, 0.78))[1:-1, 1:-1, 1:-1]
        assert dist[body].min() >= 3.0, pose
        # one connected body without tears, every bone inside it
        _, n = ndimage.label(body)
        assert n == 1, pose
        assert np.all(body[_array(phantom.labels[pose]) > 0]), pose


# ----------------------------------------------------------------------------- bones
def test_skeleton_and_bone_sizes(phantom: Phantom) -> None:
    sk = phantom.skeleton
    assert len(sk.bones) == 10
    assert sk.root.name == "palm" and sk.root.label == 1
    expected = [f"{f}_{p}" for f in ("index", "middle", "ring") for p in ("proximal", "middle", "distal")]
    assert sorted(sk.labels) == sorted(["palm", *expected])
    assert sorted(sk.labels.values()) == list(range(1, 11))
    joint_names = {j.name for j in sk.joints}
    assert joint_names == {f"{f}_{k}" for f in ("index", "middle", "ring") for k in ("mcp", "pip", "dip")}
    assert {j["name"] for j in phantom.joints} == joint_names
    for pose, image in phantom.labels.items():
        counts = np.bincount(_array(image).ravel(), minlength=11)
        assert len(counts) == 11, f"{pose}: labels outside the skeleton"
        assert counts[1:].min() >= MIN_BONE_VOXELS, f"{pose}: {counts[1:]}"
        for label in range(1, 11):  # each bone is one piece
            assert ndimage.label(_array(image) == label)[1] == 1


def test_bones_never_touch(phantom: Phantom) -> None:
    """A cartilage gap (>= 1.5 mm) separates every joint: voxels of two bones are never neighbours."""
    for pose, image in phantom.labels.items():
        labels = _array(image).astype(np.int16)
        highest = ndimage.maximum_filter(labels, size=3)  # over the 26-neighbourhood
        lowest_bone = ndimage.minimum_filter(np.where(labels > 0, labels, 99), size=3)
        bone = labels > 0
        assert not np.any(bone & ((highest > labels) | (lowest_bone < labels))), pose


def test_bones_are_rigid(phantom: Phantom) -> None:
    base_labels = _array(phantom.labels["pose0"])
    for pose, image in phantom.labels.items():
        labels = _array(image)
        for bone in phantom.skeleton.bones:
            t = phantom.transforms[pose][bone.name]
            assert t.shape == (4, 4)
            assert np.allclose(t[3], [0, 0, 0, 1])
            assert np.allclose(t[:3, :3].T @ t[:3, :3], np.eye(3), atol=1e-9)
            assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
            if pose == "pose0":
                assert np.allclose(t, np.eye(4))
            interior = ndimage.binary_erosion(base_labels == bone.label)  # boundary voxels aside
            pts = voxel_points(phantom.labels["pose0"], interior)
            mapped = pts @ t[:3, :3].T + t[:3, 3]
            hit = _lookup(image, labels, mapped) == bone.label
            assert hit.mean() >= 0.97, (pose, bone.name, hit.mean())


def _standardised(values: np.ndarray) -> np.ndarray:
    return (values - values.mean()) / values.std()


def _pulled_back(image: sitk.Image, reference: sitk.Image, mask: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Values of ``image`` at ``matrix`` applied to the voxels of ``mask`` (on ``reference``'s
    grid), linearly interpolated; only the mask's bounding box is resampled."""
    zyx = np.argwhere(mask)
    lo, hi = zyx.min(axis=0), zyx.max(axis=0) + 1
    crop = reference[int(lo[2]):int(hi[2]), int(lo[1]):int(hi[1]), int(lo[0]):int(hi[0])]
    pulled = _array(sitk.Resample(image, crop, sitk_from_matrix(matrix), sitk.sitkLinear, 0.0))
    return pulled[mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]]


def test_marrow_texture_moves_with_the_bone(phantom: Phantom) -> None:
    """A pose pulled back by a bone's true transform matches the base marrow texture; 2 mm off
    along the bone it does not (the texture is fixed in the bone, not in the scanner)."""
    base = phantom.images["pose0"]
    base_labels = _array(phantom.labels["pose0"])
    along = {j["child"]: np.asarray(j["frame"]["twist"]) for j in phantom.joints}
    along["palm"] = along["middle_proximal"]
    interiors = {b: ndimage.binary_erosion(base_labels == phantom.skeleton.labels[b], iterations=2) for b in along}
    for pose in ("pose2", "pose3"):
        corr = {}
        for shift_mm in (0.0, 2.0):
            fingers_ref, fingers_pulled = [], []
            for bone, direction in along.items():
                interior = interiors[bone]
                offset = np.eye(4)
                offset[:3, 3] = shift_mm * direction
                pulled = _pulled_back(phantom.images[pose], base, interior, phantom.transforms[pose][bone] @ offset)
                ref = _array(base)[interior]
                if bone == "palm":
                    corr["palm", shift_mm] = np.corrcoef(ref, pulled)[0, 1]
                else:  # finger bones are thin: pool them, each standardised
                    fingers_ref.append(_standardised(ref))
                    fingers_pulled.append(_standardised(pulled))
            corr["fingers", shift_mm] = np.corrcoef(np.concatenate(fingers_ref), np.concatenate(fingers_pulled))[0, 1]
        for part in ("palm", "fingers"):
            assert corr[part, 0.0] > 0.6, (pose, corr)
            assert corr[part, 2.0] < 0.3, (pose, corr)


def test_soft_tissue_texture_follows_the_palm(clean: tuple[Phantom, Phantom]) -> None:
    """Soft tissue next to the palm and far from the fingers moves with the palm (blended
    dual-quaternion rest coordinates), 2 mm off it does not match."""
    flat = clean[0]
    base = flat.images["pose0"]
    labels = _array(flat.labels["pose0"])
    body = _array(flat.body["pose0"]) > 0
    sampling = (1.0, 0.78, 0.78)
    near_palm = ndimage.distance_transform_edt(labels != 1, sampling=sampling)
    far_fingers = ndimage.distance_transform_edt(labels <= 1, sampling=sampling) > 8.0
    under_skin = ndimage.distance_transform_edt(body, sampling=sampling) > 1.5
    region = (near_palm > 0.8) & (near_palm < 3.0) & far_fingers & under_skin
    assert region.sum() > 500
    along = np.asarray(next(j for j in flat.joints if j["name"] == "middle_mcp")["frame"]["twist"])
    corr = []
    for shift_mm in (0.0, 2.0):
        offset = np.eye(4)
        offset[:3, 3] = shift_mm * along
        pulled = _pulled_back(flat.images["pose1"], base, region, flat.transforms["pose1"]["palm"] @ offset)
        corr.append(np.corrcoef(_array(base)[region], pulled)[0, 1])
    assert corr[0] > 0.85 and corr[1] < corr[0] - 0.3, corr


# ----------------------------------------------------------------------------- joints
def test_joint_truth_matches_the_transforms(phantom: Phantom) -> None:
    for joint in phantom.joints:
        c = np.asarray(joint["center"], dtype=float)
        assert c.shape == (3,)
        f, a, t = (np.asarray(joint["frame"][k], dtype=float) for k in ("flexion", "abduction", "twist"))
        assert np.allclose(np.stack([f, a, t]) @ np.stack([f, a, t]).T, np.eye(3), atol=1e-9)
        assert np.allclose(np.cross(f, a), t)
        if joint["kind"] == "hinge":
            assert np.allclose(joint["axis"], f)
        else:
            assert joint["kind"] == "ball" and joint["axis"] is None
        for pose in phantom.images:
            rel = invert_rigid(phantom.transforms[pose][joint["parent"]]) @ phantom.transforms[pose][joint["child"]]
            assert np.linalg.norm(rel[:3, :3] @ c + rel[:3, 3] - c) < 1e-6
            angles = phantom.angles[pose][joint["name"]]
            expected = (rotation_matrix(f, math.radians(angles["flexion"]))
                        @ rotation_matrix(a, math.radians(angles["abduction"]))
                        @ rotation_matrix(t, math.radians(angles["twist"])))
            assert np.allclose(rel[:3, :3], expected, atol=1e-9)
            if joint["kind"] == "hinge":
                assert np.linalg.norm(rel[:3, :3] @ f - f) < 1e-9  # the rotation axis
                assert angles["abduction"] == 0.0
            assert angles["twist"] == 0.0


def test_ranges_of_motion(phantom: Phantom) -> None:
    assert all(v == {"flexion": 0.0, "abduction": 0.0, "twist": 0.0} for v in phantom.angles["pose0"].values())
    for joint in phantom.joints:
        flex = [phantom.angles[p][joint["name"]]["flexion"] for p in phantom.angles]
        assert max(flex) - min(flex) >= 30.0, joint["name"]
        if joint["kind"] == "ball":
            abd = [phantom.angles[p][joint["name"]]["abduction"] for p in phantom.angles]
            assert max(abs(a) for a in abd) <= 12.0
            assert max(abd) - min(abd) > 0.0


def test_global_motion_is_small(phantom: Phantom) -> None:
    palm = phantom.skeleton.labels["palm"]
    pts = voxel_points(phantom.labels["pose0"], _array(phantom.labels["pose0"]) == palm)
    centroid = pts.mean(axis=0)
    moved = []
    for pose in phantom.images:
        t = phantom.transforms[pose]["palm"]
        assert rotation_angle_deg(t) <= 5.0 + 1e-9
        moved.append(np.linalg.norm(t[:3, :3] @ centroid + t[:3, 3] - centroid))
    assert max(moved) <= 8.0  # <= 4 mm shift of the hand centre plus <= 5 degrees about it
    assert max(moved) > 0.3


# ----------------------------------------------------------------------------- intensities
def test_snr_about_20_in_tissue(phantom: Phantom) -> None:
    image = _array(phantom.images["pose0"])
    body = _array(phantom.body["pose0"]) > 0
    assert image.min() >= 0.0 and np.percentile(image[body], 99.5) < 1.4
    air = ndimage.distance_transform_edt(~body, sampling=(1.0, 0.78, 0.78)) > 4.0
    sigma = np.sqrt(np.mean(image[air] ** 2) / 2.0)  # Rayleigh background: E[I^2] = 2 sigma^2
    tissue = body & (_array(phantom.labels["pose0"]) == 0)
    snr = image[tissue].mean() / sigma
    assert 17.0 < snr < 23.0, snr
    # Rician, not Gaussian: the background is positive with the Rayleigh mean/std ratio
    ratio = image[air].mean() / image[air].std()
    assert ratio == pytest.approx(math.sqrt(math.pi / 2) / math.sqrt(2 - math.pi / 2), rel=0.05)


def test_bias_field_is_smooth_and_about_15_percent(clean: tuple[Phantom, Phantom]) -> None:
    flat, biased = clean
    a, b = _array(flat.images["pose0"]), _array(biased.images["pose0"])
    body = _array(flat.body["pose0"]) > 0
    strong = body & (a > 0.2)
    ratio = b[strong] / a[strong]
    assert ratio.min() >= 0.85 - 1e-4 and ratio.max() <= 1.15 + 1e-4
    assert ratio.max() - ratio.min() > 0.05  # present over the hand, not flat
    assert np.array_equal(_array(flat.labels["pose1"]), _array(biased.labels["pose1"]))
    # smooth: neighbouring voxels differ by well under 1 %
    field = np.where(strong, b / np.where(strong, a, 1.0), np.nan)
    step = np.nanmax(np.abs(np.diff(field, axis=2)))
    assert step < 0.01


def test_tissue_contrast(phantom: Phantom) -> None:
    image = _array(phantom.images["pose0"])
    labels = _array(phantom.labels["pose0"])
    body = _array(phantom.body["pose0"]) > 0
    bones = labels > 0
    marrow = ndimage.binary_erosion(bones, iterations=2)
    cortex = bones & ~ndimage.binary_erosion(bones)
    soft = body & ~ndimage.binary_dilation(bones, iterations=2)
    air = ~ndimage.binary_dilation(body, iterations=3)
    assert image[air].mean() < 0.1
    assert image[cortex].mean() < image[marrow].mean() - 0.2  # dark shell around bright marrow
    assert image[soft].mean() > image[cortex].mean() + 0.2
    assert image[marrow].std() > 0.05  # textured marrow


# ----------------------------------------------------------------------------- landmarks, seeds
def test_landmarks_on_the_skin_and_seeds_inside(phantom: Phantom) -> None:
    ref = phantom.labels["pose0"]
    labels = _array(ref)
    body = _array(phantom.body["pose0"]) > 0
    assert len(phantom.landmarks) >= 8
    assert {"index_tip", "middle_tip", "ring_tip", "wrist"} <= set(phantom.landmarks)
    inside = ndimage.distance_transform_edt(body, sampling=(1.0, 0.78, 0.78))
    outside = ndimage.distance_transform_edt(~body, sampling=(1.0, 0.78, 0.78))
    pts = np.array(list(phantom.landmarks.values()))
    assert pts.shape == (len(phantom.landmarks), 3)
    assert np.all(_lookup(ref, labels, pts) == 0)
    assert np.all(_lookup(ref, inside + outside, pts) <= 1.5)  # within a voxel of the skin
    for bone in phantom.skeleton.bones:
        seeds = phantom.seeds[bone.name]
        assert 5 <= len(seeds) <= 20
        assert np.all(_lookup(ref, labels, seeds) == bone.label), bone.name
    background = phantom.seeds["background"]
    assert len(background) >= 15
    assert np.all(_lookup(ref, labels, background) == 0)
    in_body = _lookup(ref, body.astype(np.uint8), background)
    assert 5 <= in_body.sum() <= len(background) - 5  # both soft tissue and air


# ----------------------------------------------------------------------------- reproducibility
def test_same_seed_same_arrays_other_seed_different(phantom: Phantom, clean: tuple[Phantom, Phantom]) -> None:
    again = make_phantom("small", seed=0, n_poses=5)
    other = clean[0]  # seed 2
    for pose in phantom.images:
        assert np.array_equal(_array(again.images[pose]), _array(phantom.images[pose]))
        assert np.array_equal(_array(again.labels[pose]), _array(phantom.labels[pose]))
        assert np.array_equal(_array(again.body[pose]), _array(phantom.body[pose]))
        for bone in phantom.transforms[pose]:
            assert np.array_equal(again.transforms[pose][bone], phantom.transforms[pose][bone])
    assert again.images["pose0"].GetDirection() == phantom.images["pose0"].GetDirection()
    assert all(np.array_equal(again.seeds[k], v) for k, v in phantom.seeds.items())
    assert all(np.array_equal(again.landmarks[k], v) for k, v in phantom.landmarks.items())
    assert not np.array_equal(_array(other.labels["pose0"]), _array(phantom.labels["pose0"]))
    assert other.images["pose0"].GetDirection() != phantom.images["pose0"].GetDirection()
    assert not np.allclose(other.transforms["pose1"]["index_distal"], phantom.transforms["pose1"]["index_distal"])


def test_bad_arguments_raise_input_error() -> None:
    with pytest.raises(InputError, match="huge"):
        make_phantom("huge")
    with pytest.raises(InputError, match="n_poses"):
        make_phantom("small", n_poses=1)
    with pytest.raises(InputError, match="seed"):
        make_phantom("small", seed=-1)


# ----------------------------------------------------------------------------- files
def test_write_phantom_round_trip(phantom: Phantom, tmp_path) -> None:
    paths = write_phantom(phantom, tmp_path / "ph")
    assert set(paths["poses"]) == set(phantom.images)
    for pose, path in paths["poses"].items():
        assert path == tmp_path / "ph" / "poses" / f"{pose}.nii.gz"
        image = read_image(path)
        assert same_geometry(image, phantom.images[pose], tolerance=1e-6)
        assert np.array_equal(_array(image), _array(phantom.images[pose]))
        labels = read_image(paths["truth"] / f"labels-{pose}.nii.gz", pixel_type=None)
        assert np.array_equal(_array(labels), _array(phantom.labels[pose]))
        assert (paths["truth"] / f"body-{pose}.nii.gz").exists()
    skeleton = read_skeleton(paths["skeleton"])
    assert skeleton.labels == phantom.skeleton.labels
    assert [j.name for j in skeleton.joints] == [j.name for j in phantom.skeleton.joints]
    transforms = read_json(paths["truth"] / "transforms.json")
    assert transforms["space"] == SPACE == "LPS-mm" and transforms["base_pose"] == "pose0"
    for pose, bones in phantom.transforms.items():
        for bone, t in bones.items():
            assert np.allclose(transforms["poses"][pose][bone], t, atol=1e-8)
    joints = read_json(paths["truth"] / "joints.json")
    assert joints["space"] == "LPS-mm" and joints["base_pose"] == "pose0"
    assert [j["name"] for j in joints["joints"]] == [j["name"] for j in phantom.joints]
    assert joints["angles"]["pose3"]["middle_pip"]["flexion"] == pytest.approx(
        phantom.angles["pose3"]["middle_pip"]["flexion"])
    landmarks = read_markups(paths["landmarks"])
    assert set(landmarks) == set(phantom.landmarks)
    seeds = read_markups(paths["seeds"])
    assert set(seeds) == set(phantom.seeds)
    assert np.allclose(seeds["palm"], phantom.seeds["palm"], atol=1e-6)
    assert not list((tmp_path / "ph").rglob(".*partial*"))


def test_command_line(tmp_path) -> None:
    assert main(["--preset", "small", "--seed", "1", "--poses", "2", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "poses" / "pose1.nii.gz").exists()
    assert (tmp_path / "out" / "truth" / "joints.json").exists()
    assert read_markups(tmp_path / "out" / "seeds.mrk.json")["background"].shape[1] == 3


# ----------------------------------------------------------------------------- voxel scale
def _dice(a: np.ndarray, b: np.ndarray) -> float:
    return 2.0 * float(np.sum(a & b)) / float(a.sum() + b.sum())


def test_voxel_scale_gives_a_coarser_grid_of_the_same_hand(phantom: Phantom) -> None:
    """voxel_scale=1.25: 1.25 times larger voxels over the preset's field of view, the same
    anatomy and joint angles; the true labels move rigidly with the true transforms and agree
    with the preset's labels resampled onto the coarse grid."""
    coarse = make_phantom("small", seed=0, n_poses=5, voxel_scale=1.25)
    ref, img = phantom.images["pose0"], coarse.images["pose0"]
    assert img.GetSize() == (77, 77, 51)
    assert np.allclose(img.GetSpacing(), np.array(ref.GetSpacing()) * 1.25)
    assert img.GetDirection() == ref.GetDirection() and img.GetOrigin() == ref.GetOrigin()
    fov = np.array(img.GetSize()) * img.GetSpacing()
    assert np.all(np.abs(fov - np.array(ref.GetSize()) * ref.GetSpacing()) <= np.array(img.GetSpacing()))
    assert coarse.angles == phantom.angles
    assert coarse.skeleton.labels == phantom.skeleton.labels
    base = _array(coarse.labels["pose0"])
    for pose, image in coarse.labels.items():
        labels = _array(image)
        assert same_geometry(coarse.images[pose], img) and same_geometry(image, img)
        fine = _array(sitk.Resample(phantom.labels[pose], image, sitk.Transform(), sitk.sitkNearestNeighbor, 0))
        fine_volume = np.bincount(_array(phantom.labels[pose]).ravel(), minlength=11) * np.prod(ref.GetSpacing())
        coarse_volume = np.bincount(labels.ravel(), minlength=11) * np.prod(img.GetSpacing())
        for bone in coarse.skeleton.bones:
            assert _dice(labels == bone.label, fine == bone.label) > 0.8, (pose, bone.name)
            assert coarse_volume[bone.label] == pytest.approx(fine_volume[bone.label], rel=0.15)
            t = coarse.transforms[pose][bone.name]
            # the hand is placed at the grid's centre, which moves by less than a voxel
            assert np.abs(t - phantom.transforms[pose][bone.name]).max() < 1.0
            pts = voxel_points(coarse.labels["pose0"], ndimage.binary_erosion(base == bone.label))
            hit = _lookup(image, labels, pts @ t[:3, :3].T + t[:3, 3]) == bone.label
            assert hit.mean() >= 0.97, (pose, bone.name, hit.mean())
        body = _array(coarse.body[pose]) > 0
        assert np.all(body[labels > 0]) and ndimage.label(body)[1] == 1
    assert make_phantom("small", seed=0, n_poses=2, voxel_scale=1.0).images["pose0"].GetSize() == PRESETS["small"]
    with pytest.raises(InputError, match="voxel_scale"):
        make_phantom("small", voxel_scale=3.0)


def test_the_make_phantom_stage_passes_the_noise_and_bias_through(clean, tmp_path) -> None:
    """The workflow's phantom keys ``snr`` and ``bias`` reach the scans: a noise-free, unbiased
    subject is written exactly as make_phantom builds it, and halving the SNR doubles the noise."""
    from volpipe import stages

    noise_free, _ = clean
    tissue = _array(noise_free.body["pose0"]) > 0
    truth = _array(noise_free.images["pose0"])
    noise = {}
    for snr in (None, 20.0, 10.0):
        out = tmp_path / f"snr-{snr}"
        stages.make_phantom(out_dir=out, seed=2, n_poses=2, snr=snr, bias=0.0)
        noise[snr] = float(np.std((_array(read_image(out / "poses" / "pose0.nii.gz")) - truth)[tissue]))
    assert noise[None] == 0.0
    assert 1.7 < noise[10.0] / noise[20.0] < 2.3, noise
