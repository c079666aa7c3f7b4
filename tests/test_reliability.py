"""Interrupted runs and batches: nothing half-written is ever taken as complete, a rerun of the
documented command finishes the work, and one broken subject does not stop the others."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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
def test_killed_while_writing_nifti_then_rerun(tmp_path):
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

    proc = subprocess.Popen(_cmd(killed, killed / "config.yaml", target), cwd=killed,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    folder = killed / "results/big/phantom"
    deadline = time.time() + 600
    while time.time() < deadline and not list(folder.rglob(".*.partial-*.nii.gz")):
        time.sleep(0.02)
    assert list(folder.rglob(".*.partial-*.nii.gz")), "no NIfTI file was ever being written"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    # every file at a final name is complete: identical to the clean run's
    partial = _digests(folder, "*.nii.gz")
    assert partial and all(reference[k] == v for k, v in partial.items() if not Path(k).name.startswith("."))
    out = _resume(killed, killed / "config.yaml", target)
    assert out.returncode == 0, out.stderr[-3000:]
    final = {k: v for k, v in _digests(folder, "*.nii.gz").items() if not Path(k).name.startswith(".")}
    assert final == reference


@pytest.mark.e2e
def test_batch_keeps_going_past_a_broken_subject(tmp_path):
    """Three phantoms of different seeds and one broken subject: the good ones finish."""
    broken = tmp_path / "broken.nii.gz"
    broken.write_bytes(b"not an image at all")
    skeleton = tmp_path / "skeleton.yaml"
    skeleton.write_text("bones:\n  - {name: a, label: 1, parent: null}\n  - {name: b, label: 2, parent: a}\n")
    cfg = {
        "results": "results",
        "subjects": {
            "hand1": {"phantom": {"seed": 1, "poses": 2}},
            "hand2": {"phantom": {"seed": 2, "poses": 3}},
            "hand3": {"phantom": {"seed": 3, "poses": 2}},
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
    for s in ("hand1", "hand2", "hand3"):
        assert (tmp_path / f"results/{s}/skeleton.json").exists(), (s, text[-3000:])
    assert not (tmp_path / "results/broken/skeleton.json").exists()
