"""Scale-out through a real single-node Slurm started on this machine (``profiles/slurm``).

The module fixture installs Debian's ``slurm-wlm`` parts, ``munge``, ``slurmdbd`` and MariaDB
where missing (apt-get, as root) and starts munged, MariaDB + slurmdbd (accounting, which
``sacct`` and so the executor plugin's status polling need), slurmctld and slurmd with
``tests/slurm/start_slurm.sh``; teardown stops them with ``tests/slurm/stop_slurm.sh``.  Where
that cannot work (not root, no apt-get, packages unavailable, a daemon that does not start, the
node not idle within the timeout) every test here is skipped, and the reason says why.

Tests: a tiny two-rule-per-sample workflow through Slurm (results, one Slurm job per group,
accounting), then the real workflow on the small phantom through Slurm, whose results must agree
with the session's local run of the same config (``conftest``'s ``completed_run``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from workflow_runs import ROOT, phantom_config, snakemake

from volpipe.weights import dense_weights, read_weights

pytestmark = pytest.mark.slurm

SCRIPTS = ROOT / "tests" / "slurm"
PROFILE = ROOT / "profiles" / "slurm"
START_TIMEOUT_S = 900  # apt-get install on a fresh machine included
RUN_TIMEOUT_S = 3600  # one run of the phantom workflow on 2 busy cores
# The plugin waits 40 s before its first status query by default; a test cluster answers at once.
FAST_POLL = ["--slurm-init-seconds-before-status-checks", "2"]


# ------------------------------------------------------------------------------------- cluster
def _log_tails(state: Path, n: int = 15) -> str:
    parts = []
    for log in sorted((state / "log").glob("*.log")):
        lines = log.read_text(errors="replace").splitlines()[-n:]
        parts.append(f"--- {log.name}\n" + "\n".join(lines))
    return "\n".join(parts)


@pytest.fixture(scope="module")
def slurm(tmp_path_factory) -> dict[str, str]:
    """A running single-node Slurm; yields the environment that points clients at it."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("Slurm test cluster needs root (daemons, apt-get); not running as root")
    if shutil.which("bash") is None:
        pytest.skip("Slurm test cluster needs bash")
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        pytest.skip("snakemake-executor-plugin-slurm is not installed "
                    "(pip install snakemake-executor-plugin-slurm)")
    state = tmp_path_factory.mktemp("slurm")
    stop = [str(SCRIPTS / "stop_slurm.sh"), str(state)]
    try:
        started = subprocess.run([str(SCRIPTS / "start_slurm.sh"), str(state)], capture_output=True,
                                 text=True, timeout=START_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        subprocess.run(stop, timeout=120)
        pytest.skip(f"Slurm test cluster did not start within {START_TIMEOUT_S} s\n{_log_tails(state)}")
    if started.returncode != 0:
        subprocess.run(stop, timeout=120)
        reason = started.stderr.strip().splitlines()[-1:] or [f"exit status {started.returncode}"]
        pytest.skip(f"cannot start a Slurm test cluster: {reason[0]}\n{_log_tails(state)}")
    env = dict(os.environ, SLURM_CONF=str(state / "etc" / "slurm.conf"))
    try:
        yield env
    finally:
        subprocess.run(stop, timeout=120)


def _sacct_states(env: dict[str, str]) -> dict[str, str]:
    """Slurm job id -> state, from the accounting database, for today's jobs."""
    out = subprocess.run(["sacct", "-X", "--parsable2", "--noheader", "--starttime", "now-1days",
                          "--format=JobIdRaw,State"], env=env, capture_output=True, text=True,
                         timeout=60, check=True)
    return dict(line.split("|")[:2] for line in out.stdout.splitlines() if "|" in line)


def _tiny_results(workdir: Path) -> dict[str, tuple[int, str]]:
    """Output file (relative) -> (value, Slurm job id it was written under)."""
    found = {}
    for path in sorted(workdir.glob("*/*.txt")) + [workdir / "sum.txt"]:
        value, job_id = path.read_text().split()
        found[str(path.relative_to(workdir))] = (int(value), job_id)
    return found


# ------------------------------------------------------------------ the scripts' refusals
def _as_nobody() -> list[str] | None:
    """Command prefix that runs as an unprivileged user (None when that is not possible)."""
    if os.geteuid() != 0:
        return []
    runuser = shutil.which("runuser") or shutil.which("setpriv")
    if runuser is None:
        return None
    if runuser.endswith("runuser"):
        return [runuser, "-u", "nobody", "--"]
    return [runuser, "--reuid=65534", "--regid=65534", "--clear-groups"]


def test_start_script_refuses_without_root_and_touches_nothing(tmp_path):
    prefix = _as_nobody()
    if prefix is None:
        pytest.skip("no runuser/setpriv to drop root")
    state = tmp_path / "state"
    out = subprocess.run([*prefix, "bash", str(SCRIPTS / "start_slurm.sh"), str(state)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2, out.stderr
    assert "needs root" in out.stderr
    assert not state.exists()


def test_start_script_names_a_bad_accounting_setting(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("the root check comes first")
    env = dict(os.environ, VOLPIPE_SLURM_ACCOUNTING="flatfile")
    out = subprocess.run(["bash", str(SCRIPTS / "start_slurm.sh"), str(tmp_path / "state")],
                         env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "VOLPIPE_SLURM_ACCOUNTING=flatfile" in out.stderr


def test_stop_script_is_harmless_on_a_folder_it_did_not_start(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "slurmd.pid").write_text("999999999\n")  # no such process
    out = subprocess.run(["bash", str(SCRIPTS / "stop_slurm.sh"), str(tmp_path)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert not (tmp_path / "run" / "slurmd.pid").exists()


# ----------------------------------------------------------------------------------- tiny check
def test_tiny_workflow_runs_through_slurm_one_job_per_group(slurm, tmp_path):
    samples = ["a", "b"]  # the Snakefile's default
    t0 = time.monotonic()
    out = snakemake(SCRIPTS / "Snakefile", tmp_path, "--profile", str(PROFILE), *FAST_POLL,
                    "--group-components", "sample=1",
                    env=slurm, timeout=900)
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-5000:]
    assert "SLURM jobid" in log, "nothing was submitted to Slurm"
    elapsed = time.monotonic() - t0

    found = _tiny_results(tmp_path)
    # the values: make writes index + 2, square squares it, gather sums the squares
    for i, s in enumerate(samples):
        assert found[f"make/{s}.txt"][0] == i + 2
        assert found[f"square/{s}.txt"][0] == (i + 2) ** 2
    assert found["sum.txt"][0] == sum((i + 2) ** 2 for i in range(len(samples)))

    # every job ran inside a Slurm job; the two jobs of a sample shared one (group "sample"),
    # different samples and the ungrouped gather had their own
    job_ids = {name: job for name, (_, job) in found.items()}
    assert "none" not in job_ids.values(), job_ids
    per_sample = {s: job_ids[f"make/{s}.txt"] for s in samples}
    assert all(job_ids[f"square/{s}.txt"] == per_sample[s] for s in samples), job_ids
    assert len(set(per_sample.values())) == len(samples), job_ids
    assert job_ids["sum.txt"] not in per_sample.values()

    # the accounting database (what the plugin polls with sacct) saw them all complete
    states = _sacct_states(slurm)
    for job in set(job_ids.values()):
        assert states.get(job) == "COMPLETED", (job, states)
    print(f"tiny workflow through Slurm: {len(set(job_ids.values()))} Slurm jobs, {elapsed:.1f} s")


# ------------------------------------------------------------------------ the real workflow
# Keys whose values measure the run (wall time), not its results.
_TIMING_KEYS = frozenset({"seconds"})
# Files whose content depends on where and when the run happened, not on the results
# (the QC figure of a reposed scan prints the deform step's wall time, "seconds", in its title).
_RUN_SPECIFIC = ("logs/", "benchmarks/", "provenance.json", "qc/reposed-")


def _assert_json_equal(a, b, where: str, *, rtol: float, atol: float) -> None:
    """Same structure and strings; numbers equal within rtol/atol (timing keys skipped)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, sorted(a), sorted(b))
        for key in a:
            if key not in _TIMING_KEYS:
                _assert_json_equal(a[key], b[key], f"{where}/{key}", rtol=rtol, atol=atol)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (where, a, b)
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_json_equal(x, y, f"{where}[{i}]", rtol=rtol, atol=atol)
    elif isinstance(a, bool) or a is None or isinstance(a, str):
        assert a == b, (where, a, b)
    elif isinstance(a, int | float):
        assert isinstance(b, int | float) and not isinstance(b, bool), (where, a, b)
        assert np.isclose(a, b, rtol=rtol, atol=atol, equal_nan=True), (where, a, b)
    else:  # pragma: no cover - JSON has no other types
        raise AssertionError(f"{where}: unexpected {type(a)}")


def _compared_files(results: Path) -> list[str]:
    files = []
    for path in sorted(results.rglob("*")):
        rel = str(path.relative_to(results))
        if path.is_file() and ".zarr" not in rel and not any(s in rel for s in _RUN_SPECIFIC):
            files.append(rel)
    return files


def _assert_same_results(a: Path, b: Path) -> list[str]:
    """Two results folders of the same config hold the same results; returns the files compared.

    JSON: same keys and strings, numbers within 1e-9 (timings skipped); label maps exactly, other
    images within float32 rounding; every ``weights.zarr``: the same weight of every bone at
    every voxel; all other files (PLY, PNG, GIF, ...) byte for byte.
    """
    files = _compared_files(a)
    assert files == _compared_files(b)
    for rel in files:
        if rel.endswith(".json"):
            _assert_json_equal(json.loads((a / rel).read_text()), json.loads((b / rel).read_text()),
                               rel, rtol=1e-9, atol=1e-9)
        elif rel.endswith(".nii.gz"):
            ia, ib = sitk.ReadImage(str(a / rel)), sitk.ReadImage(str(b / rel))
            assert ia.GetSize() == ib.GetSize() and ia.GetSpacing() == ib.GetSpacing(), rel
            assert ia.GetOrigin() == ib.GetOrigin() and ia.GetDirection() == ib.GetDirection(), rel
            xa, xb = sitk.GetArrayFromImage(ia), sitk.GetArrayFromImage(ib)
            if "labels" in rel or np.issubdtype(xa.dtype, np.integer):
                assert np.array_equal(xa, xb), rel
            else:
                np.testing.assert_allclose(xa, xb, rtol=1e-6, atol=1e-6, err_msg=rel)
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    stores = sorted(str(p.relative_to(a)) for p in a.rglob("weights.zarr"))
    assert stores == sorted(str(p.relative_to(b)) for p in b.rglob("weights.zarr"))
    for rel in stores:
        wa, wb = read_weights(a / rel), read_weights(b / rel)
        assert wa.bones == wb.bones and wa.geometry == wb.geometry, rel
        np.testing.assert_allclose(dense_weights(wa), dense_weights(wb), rtol=0, atol=1e-6,
                                   err_msg=rel)
    return files + stores


@pytest.mark.e2e
def test_workflow_through_slurm_equals_a_local_run(slurm, completed_run, tmp_path):
    """The phantom's workflow through Slurm gives the results of the session's local run
    (``completed_run``, the same config but for its results folder)."""
    slurm_cfg = phantom_config(tmp_path / "slurm")
    t0 = time.monotonic()
    remote = snakemake(ROOT / "Snakefile", tmp_path / "slurm", "--configfile", str(slurm_cfg),
                       "--profile", str(PROFILE), *FAST_POLL, env=slurm, timeout=RUN_TIMEOUT_S)
    t_slurm = time.monotonic() - t0
    log = remote.stdout + remote.stderr
    (tmp_path / "slurm" / "snakemake-slurm.log").write_text(log)
    assert remote.returncode == 0, log[-5000:]
    submitted = [line for line in log.splitlines() if "submitted with SLURM jobid" in line]
    assert submitted, "nothing was submitted to Slurm"
    # group "subject": the phantom's whole per-subject DAG is one Slurm job, provenance another
    assert any("group_subject" in line for line in submitted), submitted
    assert len(submitted) == 2, submitted

    compared = _assert_same_results(completed_run["dir"] / "results", tmp_path / "slurm" / "results")
    for required in ("skeleton.json", "segmentation/labels.nii.gz", "weights.zarr",
                     "bones/bones.json", "registration/pose1.json", "reposed/pose1.json"):
        assert f"phantom/{required}" in compared, required

    # the accounting database saw every submitted job complete
    states = _sacct_states(slurm)
    for line in submitted:
        job = line.split("SLURM jobid")[1].split()[0]
        assert states.get(job) == "COMPLETED", (line, states.get(job))
    print(f"phantom workflow through Slurm: {t_slurm:.0f} s")
