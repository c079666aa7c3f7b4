"""Bad inputs: a non-zero exit, a message naming the file (or key) and the problem, and the other
subjects' results left intact.

A good phantom subject is segmented once; every case then runs the workflow on a batch of that
good subject and one broken subject (``--keep-going``), up to the stage that reads the broken
input, and checks the message and that the good subject's results are unchanged and complete.
"""

from __future__ import annotations

import gzip
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import yaml
from workflow_runs import snakemake

ROOT = Path(__file__).resolve().parents[1]


def _snakemake(workdir: Path, config: Path, *targets: str, extra: tuple[str, ...] = ()):
    return snakemake(ROOT / "Snakefile", workdir, "--configfile", str(config), "--cores", "2", "--keep-going",
                     *extra, *targets, timeout=900)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A work folder with a segmented good subject 'good' and a copy of its inputs to break."""
    work = tmp_path_factory.mktemp("batch")
    cfg = {"results": "results", "subjects": {"good": {"phantom": {"poses": 3}}}}
    cfg_path = work / "good.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    out = _snakemake(work, cfg_path, "results/good/segmentation/labels.nii.gz")
    assert out.returncode == 0, out.stderr[-3000:]
    src = work / "results/good/phantom"
    inputs = work / "inputs"
    shutil.copytree(src, inputs)
    labels = work / "results/good/segmentation/labels.nii.gz"
    return {"work": work, "inputs": inputs, "labels": labels, "digest": _digest(labels)}


def _bad_subject(batch, **overrides):
    """Config entry of a scanned subject made from the phantom copy, with overrides."""
    inputs = batch["inputs"]
    entry = {
        "poses": {p: str(inputs / f"poses/{p}.nii.gz") for p in ("pose0", "pose1", "pose2")},
        "base_pose": "pose0",
        "skeleton": str(inputs / "skeleton.yaml"),
        "seeds": str(inputs / "seeds.mrk.json"),
    }
    entry.update(overrides)
    return entry


def _broken_file(batch, name: str) -> Path:
    d = batch["work"] / "broken"
    d.mkdir(exist_ok=True)
    return d / name


def _write_array_like(batch, array: np.ndarray, name: str, *, like: str = "poses/pose1.nii.gz") -> Path:
    ref = sitk.ReadImage(str(batch["inputs"] / like))
    img = sitk.GetImageFromArray(array)
    img.CopyInformation(ref)
    path = _broken_file(batch, name)
    sitk.WriteImage(img, str(path))
    return path


# Each case: (id, function(batch) -> (config overrides of the bad subject, target path under
# results/bad[, top-level config keys]), expected words)
def _missing_pose(b):
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"),
                      "pose1": str(b["work"] / "nowhere/pose1.nii.gz")}}, "registration/pose1.json"


def _not_an_image(b):
    p = _broken_file(b, "text.nii.gz")
    p.write_text("this is not an image")
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _truncated(b):
    p = _broken_file(b, "truncated.nii.gz")
    raw = gzip.decompress((b["inputs"] / "poses/pose1.nii.gz").read_bytes())
    p.write_bytes(gzip.compress(raw[: len(raw) // 2]))
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _four_d(b):
    arr = sitk.GetArrayFromImage(sitk.ReadImage(str(b["inputs"] / "poses/pose1.nii.gz")))
    img = sitk.JoinSeries([sitk.GetImageFromArray(arr)] * 2)
    p = _broken_file(b, "fourd.nii.gz")
    sitk.WriteImage(img, str(p))
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _nan_voxels(b):
    arr = sitk.GetArrayFromImage(sitk.ReadImage(str(b["inputs"] / "poses/pose1.nii.gz")))
    arr[10, 10, 10:20] = np.nan
    p = _write_array_like(b, arr, "nan.nii.gz")
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _far_grid(b):
    img = sitk.ReadImage(str(b["inputs"] / "poses/pose1.nii.gz"))
    img.SetOrigin(tuple(np.array(img.GetOrigin()) + 400.0))
    p = _broken_file(b, "far.nii.gz")
    sitk.WriteImage(img, str(p))
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _zero_spacing(b):
    p = _broken_file(b, "zero-spacing.nii.gz")
    raw = bytearray(gzip.decompress((b["inputs"] / "poses/pose1.nii.gz").read_bytes()))
    raw[80:84] = np.float32(0.0).tobytes()  # pixdim[1]
    p.write_bytes(gzip.compress(bytes(raw)))
    return {"poses": {"pose0": str(b["inputs"] / "poses/pose0.nii.gz"), "pose1": str(p)}}, "registration/pose1.json"


def _labels_missing_bone(b):
    arr = sitk.GetArrayFromImage(sitk.ReadImage(str(b["inputs"] / "truth/labels-pose0.nii.gz")))
    arr[arr == _label_of(b, "ring_proximal")] = 0
    p = _write_array_like(b, arr.astype(np.uint8), "labels-missing.nii.gz", like="truth/labels-pose0.nii.gz")
    return {"bone_labels": str(p)}, "segmentation/labels.nii.gz"


def _labels_unclaimed(b):
    arr = sitk.GetArrayFromImage(sitk.ReadImage(str(b["inputs"] / "truth/labels-pose0.nii.gz")))
    arr[0:3, 0:3, 0:3] = 42
    p = _write_array_like(b, arr.astype(np.uint8), "labels-extra.nii.gz", like="truth/labels-pose0.nii.gz")
    return {"bone_labels": str(p)}, "segmentation/labels.nii.gz"


def _label_of(b, bone: str) -> int:
    bones = yaml.safe_load((b["inputs"] / "skeleton.yaml").read_text())["bones"]
    return next(int(x["label"]) for x in bones if x["name"] == bone)


def _skeleton_variant(b, name: str, edit):
    data = yaml.safe_load((b["inputs"] / "skeleton.yaml").read_text())
    edit(data["bones"])
    p = _broken_file(b, name)
    p.write_text(yaml.safe_dump(data))
    return {"skeleton": str(p)}, "segmentation/labels.nii.gz"


def _skeleton_cycle(b):
    def edit(bones):
        bones[0]["parent"] = bones[-1]["name"]
        bones[1]["parent"] = None
        bones[1]["parent"] = bones[2]["name"]
    return _skeleton_variant(b, "cycle.yaml", edit)


def _skeleton_two_roots(b):
    def edit(bones):
        bones[3]["parent"] = None
    return _skeleton_variant(b, "two-roots.yaml", edit)


def _skeleton_unknown_parent(b):
    def edit(bones):
        bones[2]["parent"] = "elbow"
    return _skeleton_variant(b, "unknown-parent.yaml", edit)


def _bone_without_voxels(b):
    # a label map on a finer grid where one bone is a single voxel: it vanishes on the base grid
    ref = sitk.ReadImage(str(b["inputs"] / "truth/labels-pose0.nii.gz"))
    fine = sitk.Resample(ref, [s * 3 for s in ref.GetSize()],
                         sitk.Transform(), sitk.sitkNearestNeighbor, ref.GetOrigin(),
                         tuple(s / 3 for s in ref.GetSpacing()), ref.GetDirection(), 0, ref.GetPixelID())
    arr = sitk.GetArrayFromImage(fine)
    label = _label_of(b, "ring_distal")
    zyx = np.argwhere(arr == label)[0]
    arr[arr == label] = 0
    arr[tuple(3 * (zyx // 3) + 1)] = label  # between the base grid's voxel centres
    img = sitk.GetImageFromArray(arr)
    img.CopyInformation(fine)
    p = _broken_file(b, "labels-fine.nii.gz")
    sitk.WriteImage(img, str(p))
    return {"bone_labels": str(p)}, "segmentation/labels.nii.gz"


def _seeds_unknown_label(b):
    from volpipe.io import read_markups, write_markups

    pts = read_markups(b["inputs"] / "seeds.mrk.json")
    pts["wrist_bone"] = pts.pop("background")
    p = write_markups(pts, _broken_file(b, "seeds-unknown.mrk.json"))
    return {"seeds": str(p)}, "segmentation/labels.nii.gz"


def _landmark_outside(b):
    from volpipe.io import read_markups, write_markups

    pts = read_markups(b["inputs"] / "landmarks.mrk.json")
    name = next(iter(pts))
    pts[name] = pts[name] + 1000.0
    p = write_markups(pts, _broken_file(b, "landmarks-outside.mrk.json"))
    return {"landmarks": str(p)}, "weights.zarr"


def _animation_unknown_joint(b):
    """A config-level input: the animation (rendered for every subject) names a joint the
    skeleton lacks; the bad subject (a 2-pose copy of the good one) runs up to its rendering."""
    data = yaml.safe_load((ROOT / "tests/configs/fist-short.yaml").read_text())
    data["keyframes"][1]["angles"]["thumb_mcp"] = {"flexion": 20}
    p = _broken_file(b, "thumb-wave.yaml")
    p.write_text(yaml.safe_dump(data))
    poses = {q: str(b["inputs"] / f"poses/{q}.nii.gz") for q in ("pose0", "pose1")}
    return {"poses": poses}, "animation/thumb-wave.gif", {"animations": {"thumb-wave": str(p)},
                                                          "render": {"size": [32, 32]}}


def _landmark_no_names(b):
    from volpipe.io import read_markups, write_markups

    pts = read_markups(b["inputs"] / "landmarks.mrk.json")
    pts = {f"point-{i}": v for i, v in enumerate(pts.values())}
    p = write_markups(pts, _broken_file(b, "landmarks-names.mrk.json"))
    return {"landmarks": str(p)}, "weights.zarr"


CASES = [
    ("missing pose file", _missing_pose, ["nowhere/pose1.nii.gz"]),
    ("not an image", _not_an_image, ["text.nii.gz", "not a readable image"]),
    ("truncated nii.gz", _truncated, ["truncated.nii.gz", "truncated or corrupt"]),
    ("4-D image", _four_d, ["fourd.nii.gz", "4-D"]),
    ("NaN voxels", _nan_voxels, ["nan.nii.gz", "NaN or infinite"]),
    ("grids that cannot be compared", _far_grid, ["far.nii.gz", "field of view overlaps"]),
    ("zero spacing", _zero_spacing, ["zero-spacing.nii.gz", "zero or negative voxel spacing"]),
    ("label map misses a bone", _labels_missing_bone, ["labels-missing.nii.gz", "ring_proximal"]),
    ("label no bone claims", _labels_unclaimed, ["labels-extra.nii.gz", "42"]),
    ("skeleton with a cycle", _skeleton_cycle, ["cycle.yaml", "cycle"]),
    ("skeleton with two roots", _skeleton_two_roots, ["two-roots.yaml", "exactly one root"]),
    ("skeleton with an unknown parent", _skeleton_unknown_parent, ["unknown-parent.yaml", "unknown parent 'elbow'"]),
    ("bone with no voxels", _bone_without_voxels, ["labels-fine.nii.gz", "ring_distal"]),
    ("seed label no bone claims", _seeds_unknown_label, ["seeds-unknown.mrk.json", "wrist_bone"]),
    ("landmark outside the image", _landmark_outside, ["landmarks-outside.mrk.json", "outside"]),
    ("landmarks with no matching names", _landmark_no_names, ["landmarks-names.mrk.json", "match"]),
    ("animation naming an unknown joint", _animation_unknown_joint,
     ["thumb-wave.yaml", "unknown joint 'thumb_mcp'"]),
]


@pytest.mark.parametrize(("case", "make", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_reports_and_keeps_other_results(batch, case, make, words):
    overrides, target, *top = make(batch)
    cfg = {"results": "results",
           "subjects": {"good": {"phantom": {"poses": 3}}, "bad": _bad_subject(batch, **overrides)},
           **(top[0] if top else {})}
    cfg_path = batch["work"] / "batch.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    out = _snakemake(batch["work"], cfg_path, "results/good/segmentation/labels.nii.gz",
                     f"results/bad/{target}")
    text = out.stdout + out.stderr
    assert out.returncode != 0, f"{case}: the run succeeded"
    for word in words:
        assert word in text, f"{case}: {word!r} not in the output:\n{text[-3000:]}"
    assert _digest(batch["labels"]) == batch["digest"]
    assert not (batch["work"] / f"results/bad/{target}").exists()
    again = _snakemake(batch["work"], batch["work"] / "good.yaml",
                       "results/good/segmentation/labels.nii.gz", extra=("--dry-run",))
    assert "Nothing to be done" in again.stdout + again.stderr


def test_duplicate_subject_ids(batch):
    cfg_path = batch["work"] / "dup.yaml"
    cfg_path.write_text("results: results\nsubjects:\n  good: {phantom: {poses: 3}}\n"
                        "  good: {phantom: {poses: 3, seed: 2}}\n")
    out = _snakemake(batch["work"], cfg_path, extra=("--dry-run",))
    assert out.returncode != 0
    assert "dup.yaml: line 4: key 'good' appears twice" in out.stdout + out.stderr
    assert _digest(batch["labels"]) == batch["digest"]


def test_unknown_config_key(batch):
    cfg_path = batch["work"] / "unknown.yaml"
    cfg_path.write_text(yaml.safe_dump({"results": "results", "subjects": {"good": {"phantom": {"poses": 3}}},
                                        "registraton": {"seed": 1}}))
    out = _snakemake(batch["work"], cfg_path, extra=("--dry-run",))
    assert out.returncode != 0
    assert "registraton" in out.stdout + out.stderr
    assert _digest(batch["labels"]) == batch["digest"]
