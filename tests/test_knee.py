"""Real data: per-bone registration of a knee MRI in two poses, the knee's hinge, and the base
scan reposed by the volume SSD.

``/work/shared/data/knee-mri-2poses`` (FAIR toolbox knee, courtesy Thomas Netsch, Philips): the
same knee in two flexions.  The bones (femur, tibia, patella) are segmented in the base pose
(``dataT``) from the seeds in ``tests/fixtures/knee-seeds.mrk.json`` with the skeleton
``tests/fixtures/knee-skeleton.yaml``; every bone is registered to the other pose (``dataR``) and
the joints are fitted.  Skips cleanly when the data folder or the fixtures are absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "knee-mri-2poses"
FIXTURES = Path(__file__).resolve().parent / "fixtures"
SEEDS = FIXTURES / "knee-seeds.mrk.json"
SKELETON = FIXTURES / "knee-skeleton.yaml"

pytestmark = pytest.mark.skipif(
    not (DATA / "dataT.nii.gz").exists() or not (DATA / "dataR.nii.gz").exists(),
    reason=f"knee data not found in {DATA}",
)


@pytest.fixture(scope="module")
def knee():
    if not SEEDS.exists() or not SKELETON.exists():
        pytest.skip(f"knee fixtures not found: {SEEDS.name}, {SKELETON.name}")
    from volpipe.bones import bone_summaries
    from volpipe.io import read_image
    from volpipe.register import dilate_mask, joint_pivot, region_similarity, register_pose
    from volpipe.segment import read_seeds, segment_bones
    from volpipe.skeleton import read_skeleton

    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(1)
    base = read_image(DATA / "dataT.nii.gz", what="knee pose T")
    pose = read_image(DATA / "dataR.nii.gz", what="knee pose R")
    skel = read_skeleton(SKELETON)
    seeds = read_seeds(SEEDS, skel, image=base)
    labels = segment_bones(base, skel, seeds)
    results = register_pose(base, pose, labels, skel, threads=1)
    lab = sitk.GetArrayFromImage(labels)
    similarity = {}
    for b in skel.bones:
        region = dilate_mask(lab == b.label, base.GetSpacing(), 1.5)
        similarity[b.name] = (region_similarity(base, pose, region),
                              region_similarity(base, pose, region, results[b.name].matrix))
    priors = {j.name: joint_pivot(labels, skel.bone(j.parent).label, skel.bone(j.child).label)
              for j in skel.joints}
    return {"skeleton": skel, "labels": labels, "results": results, "similarity": similarity,
            "summaries": bone_summaries(labels, skel), "priors": priors, "base": base, "pose": pose}


def test_registration_raises_ncc_inside_every_bone(knee):
    for name, (before, after) in knee["similarity"].items():
        res = knee["results"][name]
        print(f"{name}: NCC {before['ncc']:.3f} -> {after['ncc']:.3f}, MSD {before['msd']:.1f} -> "
              f"{after['msd']:.1f}, ok={res.ok} {res.reason}")
        assert after["ncc"] >= before["ncc"] + 0.15, name
        assert after["ncc"] >= 0.6, name
        assert after["msd"] < before["msd"], name
        assert after["inside"] >= 0.9, name
        assert res.ok, (name, res.reason)


def test_two_poses_give_hinges_at_the_point_closest_to_the_prior(knee):
    from volpipe.joints import fit_joints

    skel = knee["skeleton"]
    transforms = {"T": {b: np.eye(4) for b in skel.names},
                  "R": {b: r.matrix for b, r in knee["results"].items()}}
    rec = fit_joints(skel, transforms, knee["summaries"], base_pose="T", priors=knee["priors"])
    for j in rec["joints"]:
        print(f"{j['name']}: {j['kind']} rank {j['rank']} centre {np.round(j['center'], 2)} axis "
              f"{np.round(j['axis'], 3)} flexion {j['observed_deg']['R']['flexion']:.1f} deg, "
              f"singular values {np.round(j['singular_values'], 4)}")
        assert j["kind"] == "hinge" and j["rank"] == 2 and "line" in j["note"]
        axis = np.asarray(j["axis"])
        assert abs(np.linalg.norm(axis) - 1.0) < 1e-9
        offset = np.asarray(j["center"]) - np.asarray(j["prior"])
        assert abs(offset @ axis) < 1e-6  # the point of the axis closest to the prior
        assert abs(j["observed_deg"]["R"]["abduction"]) < 1e-6
        assert abs(j["observed_deg"]["R"]["twist"]) < 1e-6
    knee_joint = next(j for j in rec["joints"] if {j["parent"], j["child"]} == {"femur", "tibia"})
    # the two flexions differ clearly (see the sagittal slices), well above registration noise
    assert abs(knee_joint["observed_deg"]["R"]["flexion"]) > 10.0


def test_the_reposed_knee_has_no_holes_and_beats_the_piecewise_rigid_baseline(knee):
    """The base scan (T) deformed by the registered bone transforms, compared with the scan of
    pose R: tissue stretched over the flexed knee has pre-images that the fixed point alone does
    not find (658 voxels of the posed body without one before the Newton fallback)."""
    import scipy.ndimage as ndi

    from volpipe import deform, evaluate, weights
    from volpipe.segment import air_level, body_mask

    base, pose = knee["base"], knee["pose"]
    body = body_mask(base)
    background = air_level(base, body)  # as the repose_scan stage fills voxels without a pre-image
    voxel_weights = weights.compute_weights(knee["labels"], body, knee["skeleton"], method="harmonic")
    transforms = {name: r.matrix for name, r in knee["results"].items()}
    ssd = deform.deform_volume(base, voxel_weights, transforms, reference=pose, body=body, return_residual=True,
                               default=background)
    rigid = deform.piecewise_rigid(base, voxel_weights, transforms, reference=pose, default=background, body=body)
    # holes: voxels of the posed body (2 voxels in from its skin) that were solved but left
    # without a pre-image; the field of view's edge, whose tissue lay outside the base scan,
    # is not solved at all (no residual)
    inner = ndi.binary_erosion(sitk.GetArrayFromImage(body_mask(pose)) > 0, iterations=2)
    holes = inner & (sitk.GetArrayFromImage(ssd.valid) == 0) & (ssd.residual_vox > 0.5)
    print(f"holes: {holes.sum()} of {inner.sum()} voxels of the posed body")
    assert holes.sum() <= 1e-4 * inner.sum()
    got = evaluate.compare_to_scan(ssd.image, pose, valid=ssd.valid)
    baseline = evaluate.compare_to_scan(rigid.image, pose, valid=rigid.valid)
    for key in ("ncc_smoothed", "body_dice", "skin_distance_mm"):
        print(f"{key}: SSD {got[key]:.4f}, piecewise rigid {baseline[key]:.4f}")
    assert got["ncc_smoothed"] > baseline["ncc_smoothed"]
    assert got["body_dice"] > baseline["body_dice"]
    assert got["skin_distance_mm"] < baseline["skin_distance_mm"]
