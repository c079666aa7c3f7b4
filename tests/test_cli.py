"""The ``volpipe`` command: ``volpipe pose`` on a processed subject (``conftest.bent_subject``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from volpipe import cli, deform
from volpipe.segment import air_level, body_mask
from volpipe.spatial import invert_rigid, sitk_from_matrix
from volpipe.weights import read_weights


def _subject(bent_subject: dict[str, Path], tmp_path: Path) -> Path:
    """A ``<results>/<subject>`` folder as the workflow leaves it, holding the fixture's files."""
    d = tmp_path / "subject"
    d.mkdir()
    (d / "skeleton.json").symlink_to(bent_subject["skeleton"])
    (d / "weights.zarr").symlink_to(bent_subject["weights"], target_is_directory=True)
    (d / "registration").mkdir()
    (d / "registration" / "bent.json").symlink_to(bent_subject["registration"])
    return d


def _pose_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "pose.yaml"
    path.write_text(text)
    return path


def test_pose_reaches_the_registered_pose_from_its_joint_angle(bent_subject, tmp_path):
    subject = _subject(bent_subject, tmp_path)
    out, valid = tmp_path / "posed.nii.gz", tmp_path / "posed-valid.nii.gz"
    code = cli.main(["pose", str(subject), str(_pose_file(tmp_path, "joints:\n  b: {flexion: 25}\n")), str(out),
                     "--base", str(bent_subject["base"]), "--valid", str(valid)])
    assert code == 0
    posed = sitk.ReadImage(str(out))
    base = sitk.ReadImage(str(bent_subject["base"]))
    assert posed.GetSize() == base.GetSize()
    for got, want in ((posed.GetOrigin(), base.GetOrigin()), (posed.GetSpacing(), base.GetSpacing()),
                      (posed.GetDirection(), base.GetDirection())):
        np.testing.assert_allclose(got, want, atol=1e-6)  # (NIfTI holds float32 geometry)
    # the 25-degree flexion of joint b is the fixture's registered bend: the command's image is the
    # volume SSD of the base scan by the registered transforms, with the body mask and the air level
    record = json.loads(bent_subject["registration"].read_text())
    transforms = {b: np.array(e["matrix"]) for b, e in record["bones"].items()}
    body = body_mask(base)
    expected = deform.deform_volume(base, read_weights(bent_subject["weights"]), transforms, body=body,
                                    default=air_level(base, body))
    got = sitk.GetArrayFromImage(posed)
    np.testing.assert_allclose(got, sitk.GetArrayFromImage(expected.image), atol=1e-4)
    # its mask of voxels with a pre-image is the SSD's, on the same grid; the others hold the air level
    mask = sitk.ReadImage(str(valid))
    assert mask.GetPixelID() == sitk.sitkUInt8 and mask.GetSize() == base.GetSize()
    np.testing.assert_allclose(mask.GetOrigin(), base.GetOrigin(), atol=1e-6)
    mask_array = sitk.GetArrayFromImage(mask)
    np.testing.assert_array_equal(mask_array, sitk.GetArrayFromImage(expected.valid))
    assert 0 < (mask_array == 0).sum() < mask_array.size
    np.testing.assert_allclose(got[mask_array == 0], air_level(base, body), atol=1e-5)
    # and inside bone b, which moves rigidly, it is the scan of the bent pose
    labels = sitk.ReadImage(str(bent_subject["labels"]))
    moved = sitk.Resample(labels, base, sitk_from_matrix(invert_rigid(transforms["b"])), sitk.sitkNearestNeighbor, 0)
    inside = ndimage.binary_erosion(sitk.GetArrayFromImage(moved) == 2)
    assert inside.sum() > 20
    scan = sitk.GetArrayFromImage(sitk.ReadImage(str(bent_subject["scan"])))
    np.testing.assert_allclose(got[inside], scan[inside], atol=1e-3)


@pytest.mark.parametrize(("text", "message"), [
    ("joints:\n  nope: {flexion: 10}\n", "unknown joint 'nope'"),
    ("joints:\n  b: {flexion: 120}\n", "flexion 120 deg is outside the joint's limits"),
    ("joints:\n  b: {bend: 10}\n", "unknown angle"),
])
def test_pose_with_a_bad_pose_file_names_it_and_writes_nothing(bent_subject, tmp_path, capsys, text, message):
    subject = _subject(bent_subject, tmp_path)
    pose = _pose_file(tmp_path, text)
    out = tmp_path / "posed.nii.gz"
    assert cli.main(["pose", str(subject), str(pose), str(out), "--base", str(bent_subject["base"]),
                     "--valid", str(tmp_path / "posed-valid.nii.gz")]) == 2
    err = capsys.readouterr().err
    assert str(pose) in err and message in err
    assert not out.exists() and list(tmp_path.glob("*.nii.gz")) == []


def test_pose_of_a_subject_the_workflow_has_not_processed_says_what_is_missing(bent_subject, tmp_path):
    subject = _subject(bent_subject, tmp_path)
    (subject / "weights.zarr").unlink()
    with pytest.raises(SystemExit, match=r"has no weights\.zarr .*run the workflow first"):
        cli.main(["pose", str(subject), str(_pose_file(tmp_path, "joints: {}\n")), str(tmp_path / "o.nii.gz")])
