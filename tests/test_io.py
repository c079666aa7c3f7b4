"""volpipe.io: validated reads that name the file, atomic writes, markups and meshes."""

import gzip

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import (
    InputError,
    atomic_path,
    read_image,
    read_json,
    read_markups,
    read_ply,
    write_image,
    write_json,
    write_markups,
    write_ply,
)


def _image(shape=(6, 7, 8), value=1.0):
    img = sitk.GetImageFromArray(np.full(shape, value, dtype=np.float32))
    img.SetSpacing((0.78, 0.78, 1.0))
    img.SetOrigin((-10.0, 5.0, 3.0))
    c, s = np.cos(0.3), np.sin(0.3)
    img.SetDirection((c, -s, 0, s, c, 0, 0, 0, 1))
    return img


def test_image_round_trip_keeps_geometry(tmp_path):
    img = _image()
    path = write_image(img, tmp_path / "a.nii.gz")
    back = read_image(path)
    assert back.GetSize() == img.GetSize()
    np.testing.assert_allclose(back.GetSpacing(), img.GetSpacing(), atol=1e-6)
    np.testing.assert_allclose(back.GetOrigin(), img.GetOrigin(), atol=1e-5)
    np.testing.assert_allclose(back.GetDirection(), img.GetDirection(), atol=1e-6)
    assert not list(tmp_path.glob(".*partial*"))


def test_missing_file_is_named(tmp_path):
    with pytest.raises(InputError, match="pose 'x' file not found: .*nope.nii.gz"):
        read_image(tmp_path / "nope.nii.gz", what="pose 'x'")


def test_not_an_image(tmp_path):
    p = tmp_path / "scan.nii.gz"
    p.write_text("hello")
    with pytest.raises(InputError, match="scan.nii.gz"):
        read_image(p)


def test_truncated_image(tmp_path):
    p = write_image(_image((20, 20, 20)), tmp_path / "t.nii.gz")
    raw = gzip.decompress(p.read_bytes())
    p.write_bytes(gzip.compress(raw[: len(raw) // 2]))
    with pytest.raises(InputError, match="t.nii.gz"):
        read_image(p)


def test_four_d_image_rejected(tmp_path):
    img4 = sitk.GetImageFromArray(np.zeros((3, 4, 5, 6), dtype=np.float32), isVector=False)
    p = tmp_path / "four.nii.gz"
    sitk.WriteImage(img4, str(p))
    with pytest.raises(InputError, match="4-D"):
        read_image(p)


def test_nan_voxels_rejected(tmp_path):
    arr = np.zeros((4, 4, 4), dtype=np.float32)
    arr[1, 2, 3] = np.nan
    arr[0, 0, 0] = np.inf
    p = tmp_path / "nan.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(p))
    with pytest.raises(InputError, match="2 NaN or infinite"):
        read_image(p)


def test_degenerate_nrrd_geometry_rejected(tmp_path):
    p = tmp_path / "sp.nrrd"
    write_image(_image(), p)
    text = p.read_bytes()
    # NRRD keeps the spacing in its text header: make one axis zero.
    header_end = text.index(b"\n\n")
    header = text[:header_end].decode()
    import re

    header = re.sub(r"space directions: \(([^)]*)\)", "space directions: (0,0,0)", header, count=1)
    p.write_bytes(header.encode() + text[header_end:])
    with pytest.raises(InputError):
        read_image(p)


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_replaces_whole(tmp_path):
    target = tmp_path / "store.zarr"
    with atomic_path(target, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "a").write_text("1")
    with atomic_path(target, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "b").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == ["b"]


def test_json_is_reproducible_and_tagged(tmp_path):
    data = {"space": "LPS-mm", "m": np.eye(4), "x": np.float64(1 / 3)}
    a = write_json(data, tmp_path / "a.json").read_bytes()
    b = write_json(data, tmp_path / "b.json").read_bytes()
    assert a == b
    assert read_json(tmp_path / "a.json")["m"][2][2] == 1.0


def test_bad_json_named(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        read_json(p)


def test_markups_round_trip_and_ras(tmp_path):
    pts = {"tip": np.array([1.0, 2.0, 3.0]), "background": np.array([[0, 0, 0], [1, 1, 1.0]])}
    p = write_markups(pts, tmp_path / "m.mrk.json")
    back = read_markups(p)
    np.testing.assert_allclose(back["tip"], [[1, 2, 3]])
    assert back["background"].shape == (2, 3)
    data = read_json(p)
    data["markups"][0]["coordinateSystem"] = "RAS"
    write_json(data, p)
    np.testing.assert_allclose(read_markups(p)["tip"], [[-1, -2, 3]])


def test_markups_without_points(tmp_path):
    p = write_json({"markups": []}, tmp_path / "e.mrk.json")
    with pytest.raises(InputError, match="e.mrk.json"):
        read_markups(p)


def test_ply_round_trip(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.5]])
    f = np.array([[0, 1, 2], [0, 1, 3]])
    back_v, back_f = read_ply(write_ply(v, f, tmp_path / "m.ply"))
    np.testing.assert_allclose(back_v, v)
    np.testing.assert_array_equal(back_f, f)


@pytest.mark.parametrize("value", [0.0, -0.5])
def test_zero_or_negative_nifti_spacing_rejected(tmp_path, value):
    # ITK's NIfTI reader silently replaces such a spacing with 1 mm: volpipe must not.
    p = write_image(_image(), tmp_path / "sp.nii.gz")
    raw = bytearray(gzip.decompress(p.read_bytes()))
    raw[80:84] = np.float32(value).tobytes()  # pixdim[1] of the NIfTI-1 header
    p.write_bytes(gzip.compress(bytes(raw)))
    with pytest.raises(InputError, match="sp.nii.gz has a zero or negative voxel spacing"):
        read_image(p)


def test_atomic_files_get_normal_permissions(tmp_path):
    import os
    import stat

    umask = os.umask(0o022)
    try:
        path = write_json({"a": 1}, tmp_path / "p.json")
    finally:
        os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
