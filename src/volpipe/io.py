"""Reading and writing volpipe's files, with checks that name the file and the problem.

Every writer is atomic: it writes to a temporary name in the destination folder and renames,
so that a killed run never leaves a file that looks complete.

Physical space is SimpleITK's: LPS millimetres.  JSON files carry ``"space": "LPS-mm"``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

SPACE = "LPS-mm"

__all__ = [
    "SPACE",
    "InputError",
    "atomic_path",
    "read_image",
    "write_image",
    "read_json",
    "write_json",
    "read_markups",
    "write_markups",
    "write_ply",
    "read_ply",
    "image_geometry",
    "same_geometry",
]


class InputError(ValueError):
    """A user-supplied input is unusable; the message names the file or key and the problem."""


# ----------------------------------------------------------------------------- atomic writes
@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    Parameters
    ----------
    path : path-like
        Final destination.  Its suffixes are kept on the temporary name, so that writers that
        choose a format by extension (SimpleITK, imageio) behave the same.
    directory : bool
        Whether the output is a directory (a zarr store, say).

    Notes
    -----
    On failure the temporary path is removed and ``path`` is left as it was.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    suffix = "".join(final.suffixes)
    stem = final.name[: len(final.name) - len(suffix)] if suffix else final.name
    fd, tmp_name = tempfile.mkstemp(prefix=f".{stem}.partial-", suffix=suffix, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    if directory:
        tmp.unlink()
    try:
        yield tmp
        if tmp.is_file():
            # mkstemp makes owner-only files: give the result the permissions of a normal file
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        if directory and final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()
        raise


# ----------------------------------------------------------------------------- images
def read_image(
    path: str | os.PathLike[str],
    *,
    what: str = "image",
    pixel_type: int | None = sitk.sitkFloat32,
) -> sitk.Image:
    """Read a 3-D image and check that it is usable.

    Parameters
    ----------
    path : path-like
        NIfTI, NRRD, MHA or any format SimpleITK reads.
    what : str
        What the image is, for error messages ("pose 'open'", "label map").
    pixel_type : int or None
        SimpleITK pixel type to cast to; ``None`` keeps the stored type.

    Returns
    -------
    SimpleITK.Image
        The image with its origin, spacing and direction (LPS).

    Raises
    ------
    InputError
        If the file is missing, unreadable or truncated, not 3-D, has a non-positive spacing,
        a singular direction, or non-finite voxels.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} file not found: {p}")
    if p.is_dir():
        raise InputError(f"{what} path is a directory, not an image file: {p}")
    try:
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(p))
        reader.ReadImageInformation()
        dim = reader.GetDimension()
        size = reader.GetSize()
        ncomp = reader.GetNumberOfComponents()
    except RuntimeError as exc:
        raise InputError(f"{what} file {p} is not a readable image: {_first_line(exc)}") from exc
    if dim == 4 and size[3] == 1:
        pass  # a 4-D file with one volume is a 3-D image
    elif dim != 3:
        raise InputError(
            f"{what} file {p} is {dim}-D with size {tuple(size)}; volpipe needs one 3-D volume"
        )
    if ncomp != 1:
        raise InputError(f"{what} file {p} has {ncomp} components per voxel; volpipe needs 1")
    spacing = reader.GetSpacing()
    if any(not np.isfinite(s) or s <= 0 for s in spacing):
        raise InputError(f"{what} file {p} has a zero or negative voxel spacing {tuple(spacing)}")
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        raise InputError(
            f"{what} file {p} could not be read (truncated or corrupt?): {_first_line(exc)}"
        ) from exc
    if p.name.lower().endswith((".nii", ".nii.gz")):
        _check_nifti_data(p, what)
    if image.GetDimension() == 4:
        image = image[:, :, :, 0]
    direction = np.array(image.GetDirection()).reshape(3, 3)
    if abs(np.linalg.det(direction)) < 1e-6:
        raise InputError(f"{what} file {p} has a singular direction matrix")
    if pixel_type is not None:
        image = sitk.Cast(image, pixel_type)
    array = sitk.GetArrayViewFromImage(image)
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise InputError(f"{what} file {p} has {bad} NaN or infinite voxels")
    return image


def _check_nifti_data(path: Path, what: str) -> None:
    """Check a NIfTI file's voxel data with nibabel.

    ITK's NIfTI reader fills a truncated file with zeros and turns NaN into 0 without a word, so
    both are checked on the stored data itself.
    """
    import nibabel as nib

    try:
        with nib.openers.ImageOpener(str(path)) as fh:
            raw = nib.Nifti1Header.from_fileobj(fh, check=False)
        pixdim = [float(v) for v in raw["pixdim"][1:4]]
    except Exception as exc:  # nibabel raises several kinds for a bad header
        raise InputError(f"{what} file {path} has an unreadable NIfTI header: {_first_line(exc)}") from exc
    if any(not np.isfinite(v) or v <= 0 for v in pixdim):
        raise InputError(f"{what} file {path} has a zero or negative voxel spacing {tuple(pixdim)}")
    try:
        data = np.asanyarray(nib.load(str(path)).dataobj)
    except (OSError, EOFError, ValueError, nib.filebasedimages.ImageFileError) as exc:
        raise InputError(
            f"{what} file {path} could not be read (truncated or corrupt?): {_first_line(exc)}"
        ) from exc
    if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
        bad = int(np.count_nonzero(~np.isfinite(data)))
        raise InputError(f"{what} file {path} has {bad} NaN or infinite voxels")


def write_image(image: sitk.Image, path: str | os.PathLike[str], *, compress: bool = True) -> Path:
    """Write an image atomically, keeping its geometry.

    Parameters
    ----------
    image : SimpleITK.Image
        Image to write.
    path : path-like
        Destination (``.nii.gz``, ``.nrrd``, ``.mha``...).
    compress : bool
        Whether to ask the writer to compress.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    with atomic_path(path) as tmp:
        writer = sitk.ImageFileWriter()
        writer.SetFileName(str(tmp))
        writer.SetUseCompression(compress)
        writer.Execute(image)
    return Path(path)


def image_geometry(image: sitk.Image) -> dict[str, Any]:
    """Return the grid of ``image`` as plain lists: size, spacing, origin, direction."""
    return {
        "size": list(image.GetSize()),
        "spacing": list(image.GetSpacing()),
        "origin": list(image.GetOrigin()),
        "direction": list(image.GetDirection()),
    }


def same_geometry(a: sitk.Image, b: sitk.Image, *, tolerance: float = 1e-4) -> bool:
    """Whether two images share size, spacing, origin and direction (within ``tolerance``)."""
    ga, gb = image_geometry(a), image_geometry(b)
    if ga["size"] != gb["size"]:
        return False
    return all(
        np.allclose(ga[k], gb[k], atol=tolerance) for k in ("spacing", "origin", "direction")
    )


# ----------------------------------------------------------------------------- JSON
def _to_jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _to_jsonable(value.tolist())
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, float):
        return round(value, 9) if np.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(data: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``data`` as indented JSON atomically; numpy values become lists and numbers.

    Floats are rounded to 9 decimals so that the bytes are reproducible across platforms.
    """
    text = json.dumps(_to_jsonable(data), indent=2, sort_keys=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def read_json(path: str | os.PathLike[str], *, what: str = "JSON file") -> dict[str, Any]:
    """Read a JSON object, with an error that names the file on failure."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found: {p}")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} {p} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise InputError(f"{what} {p} must hold a JSON object, not {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- Slicer markups
_MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)


def read_markups(path: str | os.PathLike[str], *, what: str = "markups file") -> dict[str, np.ndarray]:
    """Read the control points of a 3D Slicer markups JSON file (``.mrk.json``).

    Parameters
    ----------
    path : path-like
        Markups file.  Points stored in RAS are converted to LPS.
    what : str
        What the file is, for error messages.

    Returns
    -------
    dict of str to ndarray of shape (N, 3)
        Points in LPS millimetres grouped by control-point label, in file order.  Several points
        may share a label (seed points, say).
    """
    p = Path(path)
    data = read_json(p, what=what)
    markups = data.get("markups")
    if not isinstance(markups, list) or not markups:
        raise InputError(f"{what} {p} has no 'markups' list (is it a 3D Slicer .mrk.json file?)")
    points: dict[str, list[list[float]]] = {}
    for markup in markups:
        system = str(markup.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise InputError(f"{what} {p}: unknown coordinateSystem {system!r}")
        for i, cp in enumerate(markup.get("controlPoints", [])):
            label = cp.get("label")
            pos = cp.get("position")
            if not label or not isinstance(pos, list) or len(pos) != 3:
                raise InputError(
                    f"{what} {p}: control point {i} needs a 'label' and a 3-element 'position'"
                )
            xyz = [float(v) for v in pos]
            if not all(np.isfinite(xyz)):
                raise InputError(f"{what} {p}: control point {label!r} has a non-finite position")
            if system == "RAS":
                xyz = [-xyz[0], -xyz[1], xyz[2]]
            points.setdefault(str(label), []).append(xyz)
    if not points:
        raise InputError(f"{what} {p} holds no control points")
    return {k: np.asarray(v, dtype=float) for k, v in points.items()}


def write_markups(
    points: Mapping[str, np.ndarray | list[float]], path: str | os.PathLike[str]
) -> Path:
    """Write labelled points (LPS mm) as a 3D Slicer markups JSON file.

    Parameters
    ----------
    points : mapping of str to array of shape (3,) or (N, 3)
        Points per label; a label with several points writes several control points.
    path : path-like
        Destination ``.mrk.json``.
    """
    control_points = []
    for label, value in points.items():
        arr = np.atleast_2d(np.asarray(value, dtype=float))
        for xyz in arr:
            control_points.append(
                {
                    "id": str(len(control_points) + 1),
                    "label": str(label),
                    "position": [float(v) for v in xyz],
                    "positionStatus": "defined",
                }
            )
    data = {
        "@schema": _MARKUPS_SCHEMA,
        "markups": [
            {"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
             "controlPoints": control_points}
        ],
    }
    return write_json(data, path)


# ----------------------------------------------------------------------------- meshes
def write_ply(
    vertices: np.ndarray, faces: np.ndarray, path: str | os.PathLike[str]
) -> Path:
    """Write a triangle mesh as binary little-endian PLY (vertices in LPS mm).

    Parameters
    ----------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3), integer
    path : path-like
    """
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.ascontiguousarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment space LPS-mm\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    face_rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", 3)])
    face_rec["n"] = 3
    face_rec["idx"] = f
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(v.tobytes())
            fh.write(face_rec.tobytes())
    return Path(path)


def read_ply(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh written by :func:`write_ply`.

    Returns
    -------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    """
    p = Path(path)
    raw = p.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise InputError(f"mesh file {p} is not a PLY file")
    header = raw[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"mesh file {p}: only binary little-endian PLY is read")
    nv = nf = 0
    for line in header:
        if line.startswith("element vertex"):
            nv = int(line.split()[-1])
        elif line.startswith("element face"):
            nf = int(line.split()[-1])
    body = raw[end + len(b"end_header\n"):]
    vertices = np.frombuffer(body, dtype="<f4", count=nv * 3).reshape(nv, 3).astype(float)
    rec = np.frombuffer(body, dtype=[("n", "u1"), ("idx", "<i4", 3)], count=nf, offset=nv * 12)
    return vertices, rec["idx"].astype(np.int64)


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__
