"""Shared test helpers."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest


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
