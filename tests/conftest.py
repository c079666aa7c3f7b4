"""Shared test helpers."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scenes import oblique_grid, on_grid, two_bone_limb
from workflow_runs import copy_workflow, phantom_config, snakemake_in

from volpipe.io import SPACE, write_image, write_json
from volpipe.spatial import (
    invert_rigid,
    rigid_matrix,
    rotation_matrix,
    sitk_from_matrix,
)
from volpipe.weights import write_weights

# modules whose tests share one worker under pytest-xdist: those that compare runs with the
# session's phantom run (completed_run), which each worker would otherwise make again
_SHARED_WORKER = {"test_workflow": "phantom-run", "test_slurm": "phantom-run"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With pytest-xdist (``make test`` runs ``pytest -n 2 --dist loadgroup``): the tests of a
    module go to one worker, so that its module fixtures (a segmented batch, a registered pose,
    a Slurm cluster) are made once, and the modules of :data:`_SHARED_WORKER` share one."""
    for item in items:
        module = item.module.__name__ if item.module is not None else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(_SHARED_WORKER.get(module, module)))


def kill_while_writing(cmd: Sequence[str], *, cwd: Path, folder: Path, pattern: str,
                       timeout: float = 600.0) -> list[Path]:
    """Start a Snakemake run and SIGKILL it (its whole process group) once it writes a file.

    Parameters
    ----------
    cmd : sequence of str
        The command line of the run.
    cwd : pathlib.Path
        Its working directory.
    folder : pathlib.Path
        Where to watch (recursively) for ``pattern``.
    pattern : str
        Glob of the temporary name of an output being written (e.g. ``.*.partial-*.nii.gz``).
    timeout : float
        Seconds to wait for the pattern before killing the run anyway.

    Returns
    -------
    list of pathlib.Path
        What matched ``pattern`` when the run was killed (empty if nothing did in time).
    """
    proc = subprocess.Popen(list(cmd), cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.time() + timeout
        matched: list[Path] = []
        while time.time() < deadline and proc.poll() is None:
            try:
                matched = list(folder.rglob(pattern))
            except FileNotFoundError:  # the run removed a folder while it was being scanned
                matched = []
            if matched:
                break
            time.sleep(0.02)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # it had finished
            pass
        proc.wait()
    return matched


@pytest.fixture
def kill_run() -> Callable[..., list[Path]]:
    """:func:`kill_while_writing`, for tests that interrupt a run."""
    return kill_while_writing


@pytest.fixture(scope="session")
def completed_run(tmp_path_factory) -> dict[str, Path]:
    """One complete run of the workflow (from a copy of its code, :func:`workflow_runs.copy_workflow`)
    on the small phantom (:func:`workflow_runs.phantom_config`): its folder, config and Snakefile.
    Shared by the session's end-to-end tests, which compare other runs with it."""
    tmp_path = tmp_path_factory.mktemp("e2e")
    run = {"dir": tmp_path, "config": phantom_config(tmp_path), "snakefile": copy_workflow(tmp_path / "code")}
    out = snakemake_in(run, "--configfile", str(run["config"]), "--cores", "2")
    assert out.returncode == 0, (out.stdout + out.stderr)[-5000:]
    return run


# ----------------------------------------------------------------------------- a two-bone subject
_BENT_BLEND_MM = 5.0


@pytest.fixture(scope="session")
def bent_subject(tmp_path_factory) -> dict[str, Path]:
    """Files of a two-bone subject ("a" the root, "b" its child along the grid's x axis): base
    scan, a scan of the pose (the base scan turned rigidly by "b"'s 25-degree flexion), label
    map, weights.zarr, registration and skeleton.json (joint "b" a hinge whose flexion axis is the
    grid's z axis through the grid's centre)."""
    d = tmp_path_factory.mktemp("bent_subject")
    grid = oblique_grid()
    limb = two_bone_limb(grid, blend_mm=_BENT_BLEND_MM)
    direction = np.array(grid.GetDirection()).reshape(3, 3)
    center, rest, labels, weights = limb["center"], limb["rest"], limb["labels"], limb["weights"]

    bend = rigid_matrix(rotation_matrix(direction[:, 2], np.radians(25.0)), np.zeros(3), center=center)
    transforms = {"a": np.eye(4), "b": bend}
    rest_image = on_grid(rest.astype(np.float32), grid)
    scan = sitk.Resample(rest_image, grid, sitk_from_matrix(invert_rigid(bend)), sitk.sitkLinear, 0.0)
    files = {"base": d / "base.nii.gz", "scan": d / "bent.nii.gz", "labels": d / "labels.nii.gz",
             "weights": d / "weights.zarr", "registration": d / "bent.json", "skeleton": d / "skeleton.json"}
    write_image(rest_image, files["base"])
    write_image(scan, files["scan"])
    write_image(on_grid(labels, grid), files["labels"])
    write_weights(weights, files["weights"], chunks=16)
    write_json({"space": SPACE, "base_pose": "rest", "pose": "bent",
                "bones": {b: {"matrix": m.tolist()} for b, m in transforms.items()}}, files["registration"])
    write_json({"space": SPACE, "base_pose": "rest", "root": "a",
                "bones": [{"name": "a", "label": 1, "parent": None}, {"name": "b", "label": 2, "parent": "a"}],
                "joints": [{"name": "b", "parent": "a", "child": "b", "center": center.tolist(), "kind": "hinge",
                            "frame": {"flexion": direction[:, 2].tolist(), "abduction": direction[:, 0].tolist(),
                                      "twist": direction[:, 1].tolist()},
                            "limits_deg": {"flexion": [-10, 90], "abduction": [-5, 5], "twist": [-5, 5]}}]},
               files["skeleton"])
    return files
