"""The small phantom's workflow, run once per test session and shared by the end-to-end tests
(``conftest``'s ``completed_run``; ``test_workflow`` and ``test_slurm`` compare other runs with it)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]


def phantom_config(directory: Path, **extra: Any) -> Path:
    """``directory/config.yaml``: the built-in phantom alone, results in ``directory/results``,
    one short animation rendered small (and ``extra`` top-level keys)."""
    directory.mkdir(parents=True, exist_ok=True)
    cfg = {"results": str(directory / "results"), "subjects": {"phantom": {"phantom": {}}},
           "animations": {"fist": str(ROOT / "tests/configs/fist-short.yaml")},
           "render": {"size": [96, 96]}}
    cfg.update(extra)
    path = directory / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def copy_workflow(dest: Path) -> Path:
    """A copy of the workflow's code (Snakefile, rules, scripts, profile) to edit in tests; its
    Snakefile's path."""
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / "Snakefile", dest / "Snakefile")
    for folder in ("workflow", "profiles", "config"):
        shutil.copytree(ROOT / folder, dest / folder, symlinks=True)
    schema = dest / "workflow/schemas/config.schema.yaml"
    schema.unlink()
    shutil.copy(ROOT / "src/volpipe/config.schema.yaml", schema)
    return dest / "Snakefile"


def snakemake(snakefile: Path, workdir: Path, *args: str, env: dict[str, str] | None = None,
              timeout: float = 1800) -> subprocess.CompletedProcess:
    """Snakemake (this interpreter's) with ``snakefile`` in the folder ``workdir``, its output
    captured."""
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile), "--directory", str(workdir), *args]
    return subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout)


def snakemake_in(run: dict[str, Path], *args: str) -> subprocess.CompletedProcess:
    """Snakemake with ``run["snakefile"]`` in the folder ``run["dir"]``."""
    return snakemake(run["snakefile"], run["dir"], *args)
