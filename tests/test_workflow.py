"""The Snakemake workflow: lint, DAG dry-runs, clear errors for bad configs, and one real run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _snakemake(*args, cwd=ROOT, check=False):
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"),
           "--directory", str(cwd), *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=check, timeout=1800)


def _config(tmp_path, **extra):
    cfg = {"results": str(tmp_path / "results"), "subjects": {"phantom": {"phantom": {}}},
           "animations": {"fist": str(ROOT / "tests/configs/fist-short.yaml")},
           "render": {"size": [96, 96]}}
    cfg.update(extra)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_dry_run_plans_every_stage(tmp_path):
    cfg = _config(tmp_path)
    out = _snakemake("--configfile", str(cfg), "--dry-run", "--cores", "1")
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout + out.stderr
    for rule in ("make_phantom_phantom", "segment_bones", "describe_bones", "register_pose",
                 "fit_joints", "compute_weights", "repose_scan", "render_animation",
                 "write_provenance"):
        assert rule in text, rule
    # one registration per pose, one reposed scan per non-base pose
    assert text.count("rule register_pose:") == 5 or "register_pose        5" in text.replace("\t", " ")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"colour": "red"}, "colour"),
        ({"weights": {"method": "magic"}}, "weights/method"),
        ({"subjects": {"s": {"poses": {"a": "x.nii.gz", "b": "y.nii.gz"}, "base_pose": "c",
                             "skeleton": "k.yaml", "seeds": "z.mrk.json"}}}, "base_pose 'c'"),
    ],
)
def test_malformed_config_stops_with_a_clear_message(tmp_path, extra, message):
    cfg = _config(tmp_path, **extra)
    out = _snakemake("--configfile", str(cfg), "--dry-run", "--cores", "1")
    assert out.returncode != 0
    assert message in out.stdout + out.stderr


@pytest.mark.e2e
def test_end_to_end_on_the_small_phantom(tmp_path):
    """The whole workflow on the small phantom: every contract file, figures against the truth."""
    cfg = _config(tmp_path)
    out = _snakemake("--configfile", str(cfg), "--cores", "2")
    assert out.returncode == 0, (out.stdout + out.stderr)[-5000:]
    res = tmp_path / "results" / "phantom"
    assert (res / "segmentation/labels.nii.gz").exists()
    bones = json.loads((res / "bones/bones.json").read_text())
    assert bones["space"] == "LPS-mm" and len(bones["bones"]) >= 10
    assert all((res / f"bones/{b}.ply").exists() for b in bones["bones"])
    for p in range(5):
        reg = json.loads((res / f"registration/pose{p}.json").read_text())
        assert reg["space"] == "LPS-mm" and set(reg["bones"]) == set(bones["bones"])
    sk = json.loads((res / "skeleton.json").read_text())
    assert sk["space"] == "LPS-mm" and len(sk["joints"]) == len(bones["bones"]) - 1
    assert (res / "weights.zarr").is_dir()
    for p in range(1, 5):
        assert (res / f"reposed/pose{p}.nii.gz").exists()
        figures = json.loads((res / f"reposed/pose{p}.json").read_text())
        assert figures["space"] == "LPS-mm"
    frames = sorted((res / "animation/fist").glob("frame-*.png"))
    assert frames and (res / "animation/fist.gif").stat().st_size > 0
    assert (tmp_path / "results/provenance.json").exists()

    # registration against the phantom's truth: error over each bone's base-pose voxels
    import SimpleITK as sitk

    from volpipe.spatial import apply_matrix, voxel_points

    truth_tx = json.loads((res / "phantom/truth/transforms.json").read_text())["poses"]
    labels = sitk.ReadImage(str(res / "phantom/truth/labels-pose0.nii.gz"))
    label_array = sitk.GetArrayFromImage(labels)
    voxel = float(np.mean(labels.GetSpacing()))
    for p in range(1, 5):
        reg = json.loads((res / f"registration/pose{p}.json").read_text())["bones"]
        for bone, entry in reg.items():
            pts = voxel_points(labels, label_array == bones["bones"][bone]["label"])
            err = np.linalg.norm(apply_matrix(np.array(entry["matrix"]), pts)
                                 - apply_matrix(np.array(truth_tx[f"pose{p}"][bone]), pts), axis=1)
            assert err.mean() / voxel < 0.5, (p, bone, err.mean() / voxel)

    # weights in [0, 1], summing to 1, one-hot in bone voxels
    import zarr

    store = zarr.open_group(str(res / "weights.zarr"), mode="r")
    w = np.asarray(store["weights"][:])
    assert w.min() >= 0 and w.max() <= 1
    np.testing.assert_allclose(w.sum(axis=-1), 1.0, atol=1e-4)
    seg = sitk.GetArrayFromImage(sitk.ReadImage(str(res / "segmentation/labels.nii.gz")))
    assert np.all(w[seg > 0][:, 0] == 1.0)

    # the reposed volume matches the scan in the bones
    for p in range(1, 5):
        figures = json.loads((res / f"reposed/pose{p}.json").read_text())
        assert figures["ssd"]["bone_dice_mean"] > 0.8, (p, figures["ssd"])

    # joint centres against the phantom's truth
    truth = json.loads((res / "phantom/truth/joints.json").read_text())
    true_centres = {j["name"]: np.array(j["center"]) for j in truth["joints"]}
    for j in sk["joints"]:
        err = np.linalg.norm(np.array(j["center"]) - true_centres[j["name"]])
        if j["axis"] is not None:
            axis = np.array(j["axis"]) / np.linalg.norm(j["axis"])
            d = np.array(j["center"]) - true_centres[j["name"]]
            err = np.linalg.norm(d - axis * (d @ axis))
        assert err < 1.5, (j["name"], err)

    # a second run has nothing to do
    again = _snakemake("--configfile", str(cfg), "--cores", "2", "--dry-run")
    assert again.returncode == 0
    assert "Nothing to be done" in again.stdout + again.stderr
