"""Interrupted runs and batches: nothing half-written is ever taken as complete, a rerun of the
documented command finishes the work, and one broken subject does not stop the others."""

from __future__ import annotations

import hashlib
import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _cmd(workdir: Path, config: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "snakemake", "--snakefile", str(ROOT / "Snakefile"),
            "--directory", str(workdir), "--configfile", str(config), "--cores", "2", *args]


def _resume(workdir: Path, config: Path, *targets: str) -> subprocess.CompletedProcess:
    """The documented command after an interrupted run: ``volpipe run --resume``."""
    cmd = [sys.executable, "-m", "volpipe.cli", "run", "--resume", "--configfile", str(config),
           "--cores", "2", *targets]
    return subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=900)


def _digests(root: Path, pattern: str) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob(pattern)) if p.is_file()}


@pytest.mark.e2e
def test_killed_while_writing_nifti_then_rerun(tmp_path, kill_run):
    """SIGKILL the phantom rule while it writes its NIfTI files, rerun: same bytes as a clean run."""
    cfg = {"results": "results", "subjects": {"big": {"phantom": {"preset": "paper", "poses": 2}}}}
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    for d in (clean, killed):
        d.mkdir()
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    target = "results/big/phantom/skeleton.yaml"
    out = subprocess.run(_cmd(clean, clean / "config.yaml", target), cwd=clean,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    reference = _digests(clean / "results/big/phantom", "*.nii.gz")

    folder = killed / "results/big/phantom"
    assert kill_run(_cmd(killed, killed / "config.yaml", target), cwd=killed, folder=folder,
                    pattern=".*.partial-*.nii.gz"), "no NIfTI file was ever being written"
    # every file at a final name is complete: identical to the clean run's
    partial = _digests(folder, "*.nii.gz")
    assert partial and all(reference[k] == v for k, v in partial.items() if not Path(k).name.startswith("."))
    out = _resume(killed, killed / "config.yaml", target)
    assert out.returncode == 0, out.stderr[-3000:]
    final = {k: v for k, v in _digests(folder, "*.nii.gz").items() if not Path(k).name.startswith(".")}
    assert final == reference


@pytest.mark.e2e
def test_batch_keeps_going_past_a_broken_subject(tmp_path):
    """Three phantoms of different seeds and sizes and one broken subject, as one batch with
    --keep-going: the good ones reach their skeletons, the broken one is reported by name."""
    import SimpleITK as sitk

    broken = tmp_path / "broken.nii.gz"
    broken.write_bytes(b"not an image at all")
    skeleton = tmp_path / "skeleton.yaml"
    skeleton.write_text("bones:\n  - {name: a, label: 1, parent: null}\n  - {name: b, label: 2, parent: a}\n")
    cfg = {
        "results": "results",
        "subjects": {
            "hand1": {"phantom": {"seed": 1, "poses": 2}},  # 96 x 96 x 64 voxels
            "hand2": {"phantom": {"seed": 2, "poses": 3, "voxel_scale": 1.25}},  # 77 x 77 x 51
            "hand3": {"phantom": {"seed": 3, "poses": 2, "voxel_scale": 1.5}},  # 64 x 64 x 43
            "broken": {"poses": {"rest": str(broken), "bent": str(broken)}, "base_pose": "rest",
                       "skeleton": str(skeleton), "bone_labels": str(broken)},
        },
    }
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    targets = [f"results/{s}/skeleton.json" for s in cfg["subjects"]]
    out = subprocess.run(_cmd(tmp_path, tmp_path / "config.yaml", "--keep-going", *targets),
                         cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    text = out.stdout + out.stderr
    assert out.returncode != 0
    assert "broken.nii.gz" in text and "not a readable image" in text
    # every failed job is the broken subject's: Snakemake names its outputs and log
    failed = []
    for block in text.split("Error in rule ")[1:]:
        fields = itertools.takewhile(lambda line: line.startswith("    "), block.splitlines()[1:])
        failed.append([f.strip() for f in fields if f.strip().startswith(("output:", "log:"))])
    assert failed and all(lines and all("results/broken/" in line for line in lines) for lines in failed), failed
    sizes = {}
    for s in ("hand1", "hand2", "hand3"):
        assert (tmp_path / f"results/{s}/skeleton.json").exists(), (s, text[-3000:])
        labels = sitk.ReadImage(str(tmp_path / f"results/{s}/segmentation/labels.nii.gz"))
        scan = sitk.ReadImage(str(tmp_path / f"results/{s}/phantom/poses/pose0.nii.gz"))
        assert labels.GetSize() == scan.GetSize() and np.allclose(labels.GetSpacing(), scan.GetSpacing())
        sizes[s] = labels.GetSize()
    assert sizes == {"hand1": (96, 96, 64), "hand2": (77, 77, 51), "hand3": (64, 64, 43)}
    assert not (tmp_path / "results/broken/skeleton.json").exists()
