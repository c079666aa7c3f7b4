"""The repose_scan stage's deformation engines: in memory, chunked on dask's threaded scheduler,
and chunked on a dask distributed cluster (a LocalCluster) given by its address."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe import deform, stages
from volpipe.io import InputError
from volpipe.segment import air_level, body_mask


@pytest.fixture(scope="module")
def case(bent_subject: dict[str, Path]) -> dict[str, Path]:
    """The two-bone subject of ``conftest.bent_subject``."""
    return bent_subject


def _repose(case: dict[str, Path], out: Path, **kwargs) -> tuple[np.ndarray, dict]:
    stages.repose_scan(**{k: str(v) for k, v in case.items()}, out_image=out / "bent.nii.gz",
                       out_figures=out / "bent.json", threads=2, **kwargs)
    assert not list(out.glob(".*.chunked-*")), "the chunked engine left its temporary stores"
    image = sitk.ReadImage(str(out / "bent.nii.gz"))
    grid = sitk.ReadImage(str(case["scan"]))
    assert image.GetSize() == grid.GetSize() and np.allclose(image.GetDirection(), grid.GetDirection())
    return sitk.GetArrayFromImage(image), json.loads((out / "bent.json").read_text())


def test_chunked_engine_on_a_local_cluster_equals_the_threaded_scheduler(case, tmp_path):
    from distributed import LocalCluster

    options = {"blend": "linear", "engine": "chunked", "chunks": 16}
    threaded, threaded_figures = _repose(case, tmp_path / "threaded", options=options)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        distributed, distributed_figures = _repose(case, tmp_path / "cluster", options=options,
                                                   scheduler=cluster.scheduler_address)
        ran = cluster.scheduler.transition_counter
    # the cluster did the work: at least one transition per block (2 x 2 x 2 blocks of 16 voxels)
    assert ran >= 8, ran
    np.testing.assert_array_equal(distributed, threaded)
    assert distributed_figures == threaded_figures
    assert threaded_figures["engine"] == "chunked"
    # and it is deform_chunked's result on the scan's grid, from the base scan (with the body mask
    # that the weights stage uses) and weights.zarr, the voxels without a pre-image at the base
    # scan's air level
    base = sitk.ReadImage(str(case["base"]))
    air = air_level(base, body_mask(base))
    assert threaded_figures["background"] == pytest.approx(air)
    rest = deform.write_volume_zarr(base, tmp_path / "rest.zarr", body=body_mask(base))
    direct = deform.deform_chunked(rest, case["weights"], _transforms(case), tmp_path / "direct.zarr", chunks=16,
                                   reference=sitk.ReadImage(str(case["scan"])), default=air)
    np.testing.assert_array_equal(threaded, sitk.GetArrayFromImage(deform.read_volume_zarr(direct)))
    valid = sitk.GetArrayFromImage(deform.read_volume_zarr(direct, array="labels/valid/0")) > 0
    assert np.all(threaded[~valid] == np.float32(air)) and not valid.all()
    assert 0.5 < threaded_figures["ssd"]["valid_fraction"] <= 1.0


def _transforms(case: dict[str, Path]) -> dict[str, np.ndarray]:
    record = json.loads(case["registration"].read_text())
    return {b: np.array(e["matrix"]) for b, e in record["bones"].items()}


def test_memory_engine_is_the_default_ignores_a_scheduler_and_equals_chunked(case, tmp_path, caplog):
    default, figures = _repose(case, tmp_path / "default", options={"blend": "linear"})
    with caplog.at_level("WARNING", logger="volpipe"):
        same, _ = _repose(case, tmp_path / "memory", options={"engine": "memory"}, scheduler="tcp://127.0.0.1:9")
    np.testing.assert_array_equal(same, default)
    assert figures["engine"] == "memory" and figures["method"] == "scan"
    # the chunked engine gives the memory engine's result by either method (the scan in its
    # default blocks, the fixed point with the memory engine's warm-start segment, 64)
    chunked, chunked_figures = _repose(case, tmp_path / "chunked", options={"engine": "chunked"})
    assert chunked_figures["method"] == "scan"
    np.testing.assert_allclose(chunked, default, atol=1e-4)
    assert chunked_figures["ssd"] == pytest.approx(figures["ssd"], abs=1e-6)
    fixed, fixed_figures = _repose(case, tmp_path / "fixed", options={"method": "fixed-point"})
    chunked, chunked_figures = _repose(case, tmp_path / "chunked_fixed",
                                       options={"engine": "chunked", "chunks": 64, "method": "fixed-point"})
    assert chunked_figures["method"] == "fixed-point"
    np.testing.assert_allclose(chunked, fixed, atol=1e-4)
    assert chunked_figures["ssd"] == pytest.approx(fixed_figures["ssd"], abs=1e-6)
    assert "only the chunked engine uses it" in caplog.text
    # the scan conversion reposes the scan as well
    for name in ("ncc_smoothed", "body_dice", "skin_distance_mm"):
        assert figures["ssd"][name] == pytest.approx(fixed_figures["ssd"][name], abs=0.01), name


def test_unknown_engine_is_an_input_error(case, tmp_path):
    with pytest.raises(InputError, match="deform/engine"):
        _repose(case, tmp_path / "bad", options={"engine": "gpu"})


def test_chunked_engine_removes_what_a_killed_run_of_the_same_output_left(case, tmp_path):
    out = tmp_path / "out"
    stale = out / ".bent.nii.gz.chunked-killed"
    other = out / ".other.nii.gz.chunked-running"  # another pose's job, maybe still running
    for d in (stale, other):
        (d / "rest.zarr").mkdir(parents=True)
    stages.repose_scan(**{k: str(v) for k, v in case.items()}, out_image=out / "bent.nii.gz",
                       out_figures=out / "bent.json", options={"engine": "chunked", "chunks": 16})
    assert not stale.exists() and other.is_dir()
    assert (out / "bent.nii.gz").exists()
