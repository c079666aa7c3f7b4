"""The Snakemake workflow: lint, DAG dry-runs, clear errors for bad configs, and one real run."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import yaml
from workflow_runs import phantom_config, snakemake, snakemake_in

ROOT = Path(__file__).resolve().parents[1]


def _snakemake(*args, cwd=ROOT):
    return snakemake(ROOT / "Snakefile", cwd, *args)


def test_dry_run_plans_every_stage(tmp_path):
    cfg = phantom_config(tmp_path)
    out = _snakemake("--configfile", str(cfg), "--dry-run", "--cores", "1")
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout + out.stderr
    for rule in ("make_phantom_phantom", "segment_bones", "describe_bones", "register_pose",
                 "fit_joints", "compute_weights", "repose_scan", "leave_one_out", "render_animation",
                 "write_provenance"):
        assert rule in text, rule
    # one registration per pose, one reposed scan per non-base pose
    assert text.count("rule register_pose:") == 5 or "register_pose        5" in text.replace("\t", " ")


def test_a_users_config_replaces_the_built_in_one(tmp_path):
    # a config of its own: its subjects and animations only (Snakemake merges a --configfile into
    # the Snakefile's, which would add the built-in phantom and its animations to every run)
    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump({"results": str(tmp_path / "results"), "subjects": {"other": {"phantom": {}}}}))
    out = _snakemake("--configfile", str(cfg), "--dry-run", "--cores", "1")
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout + out.stderr
    assert "make_phantom_other" in text and "segment_bones" in text
    assert "make_phantom_phantom" not in text and "render_animation" not in text


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"colour": "red"}, "colour"),
        ({"weights": {"method": "magic"}}, "weights/method"),
        ({"weights": {"sharpness": 0.5}}, "weights/sharpness"),
        ({"subjects": {"s": {"poses": {"a": "x.nii.gz", "b": "y.nii.gz"}, "base_pose": "c",
                             "skeleton": "k.yaml", "seeds": "z.mrk.json"}}}, "base_pose 'c'"),
    ],
)
def test_malformed_config_stops_with_a_clear_message(tmp_path, extra, message):
    cfg = phantom_config(tmp_path, **extra)
    out = _snakemake("--configfile", str(cfg), "--dry-run", "--cores", "1")
    assert out.returncode != 0
    assert message in out.stdout + out.stderr


def _planned(out) -> dict[str, int]:
    """Rule -> job count from a dry-run's "Job stats" table."""
    text = out.stdout + out.stderr
    if "Nothing to be done" in text:
        return {}
    assert "Job stats:" in text, text[-3000:]
    lines = text.split("Job stats:")[1].splitlines()[3:]
    counts = {}
    for line in lines:
        parts = line.split()
        if len(parts) != 2 or parts[0] == "total":
            break
        counts[parts[0]] = int(parts[1])
    return counts


@pytest.mark.e2e
def test_end_to_end_on_the_small_phantom(completed_run):
    """The whole workflow on the small phantom: every contract file, figures against the truth."""
    tmp_path, cfg = completed_run["dir"], completed_run["config"]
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
        # the mask of the reposed voxels with a pre-image, on the scan's grid
        valid = sitk.ReadImage(str(res / f"reposed/valid/pose{p}.nii.gz"))
        scan = sitk.ReadImage(str(res / f"phantom/poses/pose{p}.nii.gz"))
        assert valid.GetPixelID() == sitk.sitkUInt8 and valid.GetSize() == scan.GetSize()
        np.testing.assert_allclose(valid.GetDirection(), scan.GetDirection(), atol=1e-6)
        mask = sitk.GetArrayFromImage(valid)
        assert set(np.unique(mask).tolist()) <= {0, 1}
        assert mask.mean() == pytest.approx(figures["ssd"]["valid_fraction"], abs=1e-9)
    frames = sorted((res / "animation/fist").glob("frame-*.png"))
    assert frames and (res / "animation/fist.gif").stat().st_size > 0
    assert (tmp_path / "results/provenance.json").exists()

    # registration against the phantom's truth: error over each bone's base-pose voxels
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
    top = w.max(axis=-1)  # and only there (one-hot means bone to the deform stage)
    assert not np.any((top >= 1 - 1e-6) & (w.sum(axis=-1) - top <= 1e-6) & (seg == 0))
    # the sharpness was calibrated on the 4 other poses: the best-scoring candidate was kept
    from volpipe.weights import SHARPNESS_CANDIDATES, SHARPNESS_LIMIT

    calibration = store.attrs["sharpness_calibration"]
    scores = {float(c): v for c, v in calibration["scores"].items()}
    assert calibration["poses"] == 4 and set(SHARPNESS_CANDIDATES) <= set(scores)
    assert store.attrs["sharpness"] == max(scores, key=scores.get)
    for power in sorted(scores):  # past the candidates only while the largest power tried won
        if power > max(SHARPNESS_CANDIDATES):
            assert power <= SHARPNESS_LIMIT
            before = {c: v for c, v in scores.items() if c < power}
            assert max(before, key=before.get) == max(before), scores
    assert store.attrs["contacts"] == "separate"  # the default: no weight across touching fingers

    # the reposed volume matches the scan in the bones
    for p in range(1, 5):
        figures = json.loads((res / f"reposed/pose{p}.json").read_text())
        assert figures["ssd"]["bone_dice_mean"] > 0.8, (p, figures["ssd"])

    # leave-one-pose-out: each pose reached by joint angles from the joints fitted without it
    loo = json.loads((res / "validation/leave-one-out.json").read_text())
    assert loo["space"] == "LPS-mm" and loo["skipped"] == {} and set(loo["poses"]) == {f"pose{p}" for p in range(1, 5)}
    for p, record in loo["poses"].items():
        assert "pose0" in record["joints_fitted_from"] and p not in record["joints_fitted_from"]
        reached, registered = record["figures"]["all_angles"], record["figures"]["registered"]
        assert record["centroid_error_mm"]["all_angles"]["max"] < 1.0, (p, record["centroid_error_mm"])
        assert reached["ncc_smoothed"] > registered["ncc_smoothed"] - 0.005, (p, reached, registered)
        assert reached["bone_dice_mean"] > 0.8, (p, reached)
        # within the limits the figures can only fall from there, and the clipped angles are named
        assert record["figures"]["within_limits"]["ncc_smoothed"] <= reached["ncc_smoothed"] + 1e-3
        if record["figures"]["within_limits"]["ncc_smoothed"] < reached["ncc_smoothed"] - 1e-3:
            assert record["angles_beyond_limits_deg"], p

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
    again = snakemake_in(completed_run, "--configfile", str(cfg), "--cores", "2", "--dry-run")
    assert again.returncode == 0
    assert "Nothing to be done" in again.stdout + again.stderr


@pytest.mark.e2e
def test_rerun_policy(completed_run):
    """Render options rerun rendering only; registration options rerun registration and what
    depends on it; a comment edited in a script reruns nothing."""
    cfg = str(completed_run["config"])

    def changed(name: str, section: str, values: dict) -> str:
        data = yaml.safe_load(completed_run["config"].read_text())
        data.setdefault(section, {}).update(values)
        path = completed_run["dir"] / name
        path.write_text(yaml.safe_dump(data))
        return str(path)

    render = _planned(snakemake_in(completed_run, "--configfile", changed("render.yaml", "render", {"size": [64, 64]}),
                                      "--dry-run", "--cores", "1"))
    # provenance.json records the resolved config, so it is rewritten on any config change
    assert set(render) == {"render_animation", "plot_animation", "write_provenance", "all"}, render
    reg = _planned(snakemake_in(completed_run, "--configfile",
                                   changed("registration.yaml", "registration", {"dilate_mm": 2.0}),
                                   "--dry-run", "--cores", "1"))
    assert {"register_pose", "fit_joints", "compute_weights", "repose_scan", "render_animation"} <= set(reg)
    assert "segment_bones" not in reg and "make_phantom_phantom" not in reg
    script = completed_run["snakefile"].parent / "workflow/scripts/compute_weights.py"
    script.write_text(script.read_text() + "# an edited comment\n")
    assert _planned(snakemake_in(completed_run, "--configfile", cfg, "--dry-run", "--cores", "1")) == {}


def _tree_digest(root: Path) -> dict[str, str]:
    import hashlib

    skip = ("logs", "benchmarks")
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not any(part in skip for part in p.relative_to(root).parts)
    }


@pytest.mark.e2e
def test_two_runs_from_scratch_give_identical_bytes(completed_run, tmp_path):
    """NIfTI, JSON, PNG, PLY and zarr chunks: the same bytes from a second run from scratch."""
    run = {"dir": tmp_path, "config": phantom_config(tmp_path), "snakefile": completed_run["snakefile"]}
    out = snakemake_in(run, "--configfile", str(run["config"]), "--cores", "2")
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    first = _tree_digest(completed_run["dir"] / "results")
    second = _tree_digest(tmp_path / "results")
    assert first.keys() == second.keys()
    differ = [k for k in first if first[k] != second[k] and not k.endswith("provenance.json")]
    assert not differ, differ
    prov = json.loads((tmp_path / "results/provenance.json").read_text())
    assert prov["versions"]["snakemake"] and prov["versions"]["SimpleITK"] and prov["config"]["subjects"]


@pytest.mark.e2e
def test_killed_while_writing_weights_then_rerun(completed_run, tmp_path, kill_run):
    """SIGKILL the run while it writes weights.zarr: nothing half-written is taken as complete,
    and rerunning the documented command gives the uninterrupted result."""
    import shutil

    run = {"dir": tmp_path, "config": phantom_config(tmp_path), "snakefile": completed_run["snakefile"]}
    shutil.copytree(completed_run["dir"] / "results", tmp_path / "results")
    shutil.rmtree(tmp_path / "results/.snakemake", ignore_errors=True)
    reference = _tree_digest(completed_run["dir"] / "results/phantom/weights.zarr")
    res = tmp_path / "results/phantom"
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(run["snakefile"]), "--directory",
           str(tmp_path), "--configfile", str(run["config"]), "--cores", "2", "--forcerun",
           "compute_weights", "--until", "compute_weights"]
    assert kill_run(cmd, cwd=tmp_path, folder=res, pattern=".weights.partial-*"), \
        "the weights store was never being written"
    # what is at the final name is either absent or the old complete store, never a partial one
    snakemake_in(run, "--configfile", str(run["config"]), "--unlock")  # = volpipe run --resume
    again = snakemake_in(run, "--configfile", str(run["config"]), "--cores", "2", "--until",
                            "compute_weights")
    assert again.returncode == 0, (again.stdout + again.stderr)[-3000:]
    assert _tree_digest(res / "weights.zarr") == reference


@pytest.mark.e2e
def test_chunked_engine_on_a_dask_cluster_through_the_workflow(completed_run, tmp_path):
    """deform: {engine: chunked, scheduler: <address>} runs repose_scan's blocks on that dask
    cluster (a LocalCluster listening on TCP, reached from the Snakemake job's process);
    changing only the scheduler address reruns nothing, changing the engine reruns reposing
    and what shows it, not rendering."""
    import shutil

    from distributed import LocalCluster

    base = yaml.safe_load(completed_run["config"].read_text())

    def config(name: str, results: Path, **deform) -> str:
        path = tmp_path / name
        path.write_text(yaml.safe_dump({**base, "results": str(results), "deform": deform}))
        return str(path)

    # dry-runs against the completed run (its metadata records the params)
    done = Path(base["results"])
    moved = _planned(snakemake_in(completed_run, "--configfile",
                                     config("sched.yaml", done, scheduler="tcp://127.0.0.1:1"),
                                     "--dry-run", "--cores", "1"))
    assert set(moved) <= {"write_provenance", "all"}, moved
    chunked = _planned(snakemake_in(completed_run, "--configfile", config("chunked.yaml", done, engine="chunked"),
                                       "--dry-run", "--cores", "1"))
    assert {"repose_scan", "plot_reposed"} <= set(chunked), chunked
    assert not {"render_animation", "compute_weights", "register_pose"} & set(chunked), chunked

    # a real run, in a copy of the results
    shutil.copytree(done, tmp_path / "results")
    run = {"dir": tmp_path, "snakefile": completed_run["snakefile"]}
    target = f"{tmp_path}/results/phantom/reposed/pose1.json"
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp://",
                      dashboard_address=None) as cluster:
        cfg = config("cluster.yaml", tmp_path / "results", engine="chunked", chunks=32,
                     scheduler=cluster.scheduler_address)
        out = snakemake_in(run, "--configfile", cfg, "--cores", "2", "--forcerun", "repose_scan",
                              "--allowed-rules", "repose_scan", target)
        ran = cluster.scheduler.transition_counter
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    assert ran >= 8, ran  # the cluster computed the blocks
    figures = json.loads(Path(target).read_text())
    assert figures["engine"] == "chunked"
    assert figures["ssd"]["bone_dice_mean"] > 0.8, figures["ssd"]
    log = (tmp_path / "results/phantom/logs/repose_scan-pose1.log").read_text()
    assert cluster.scheduler_address in log
    assert not list((tmp_path / "results/phantom/reposed").glob(".*.chunked-*"))
