"""The repose_scan stage's deformation engines: in memory, chunked on dask's threaded scheduler,
and chunked on a dask distributed cluster (a LocalCluster) given by its address."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe import deform, stages
from volpipe.io import SPACE, InputError, image_geometry, write_image, write_json
from volpipe.segment import air_level, body_mask
from volpipe.spatial import (
    grid_points,
    invert_rigid,
    rigid_matrix,
    rotation_matrix,
    sitk_from_matrix,
)
from volpipe.weights import VoxelWeights, write_weights

SIZE = (28, 22, 20)  # x, y, z
BLEND_MM = 5.0


def _grid() -> sitk.Image:
    img = sitk.Image(list(SIZE), sitk.sitkFloat32)
    img.SetSpacing((0.9, 0.8, 1.1))
    img.SetOrigin((-8.0, 15.0, 3.0))
    img.SetDirection(tuple(rotation_matrix([1.0, -2.0, 2.5], 0.3).ravel()))
    return img


def _like(array: np.ndarray, grid: sitk.Image) -> sitk.Image:
    img = sitk.GetImageFromArray(array)
    img.CopyInformation(grid)
    return img


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> dict[str, Path]:
    """Files of a two-bone subject ("a" the root, "b" its child along the grid's x axis): base
    scan, a scan of the pose (the base scan turned rigidly by "b"'s 25-degree flexion), label
    map, weights.zarr, registration and skeleton.json."""
    d = tmp_path_factory.mktemp("repose")
    grid = _grid()
    pts = grid_points(grid)
    direction = np.array(grid.GetDirection()).reshape(3, 3)
    nx, ny, nz = SIZE
    center = pts[nz // 2, ny // 2, nx // 2]
    rel = pts - center
    s = rel @ direction[:, 0]
    radial = np.linalg.norm(rel - s[..., None] * direction[:, 0], axis=-1)
    body = (radial < 6.5) & (np.abs(s) < 10.5)
    texture = 60 + 15 * np.sin(0.7 * pts[..., 0]) * np.cos(0.5 * pts[..., 1]) + 10 * np.sin(0.6 * pts[..., 2])
    bone = (radial < 2.5) & (np.abs(s) > BLEND_MM) & (np.abs(s) < 9.0)
    rest = np.where(body, texture, 0.0) + np.where(bone, 80.0, 0.0)
    labels = np.where(bone & (s < 0), 1, np.where(bone & (s > 0), 2, 0)).astype(np.uint16)

    t = np.clip((s + BLEND_MM) / (2 * BLEND_MM), 0.0, 1.0)
    wb = (3 * t**2 - 2 * t**3).astype(np.float32)
    wa = (1 - wb).astype(np.float32)
    first_b = wb > wa
    idx = np.stack([np.where(first_b, 1, 0), np.where(first_b, 0, 1)], -1).astype(np.uint8)
    w = np.stack([np.maximum(wa, wb), np.minimum(wa, wb)], -1).astype(np.float32)
    idx[..., 1] = np.where(w[..., 1] > 0, idx[..., 1], idx[..., 0])
    weights = VoxelWeights(idx, w, ["a", "b"], image_geometry(grid), method="test")

    bend = rigid_matrix(rotation_matrix(direction[:, 2], np.radians(25.0)), np.zeros(3), center=center)
    transforms = {"a": np.eye(4), "b": bend}
    rest_image = _like(rest.astype(np.float32), grid)
    scan = sitk.Resample(rest_image, grid, sitk_from_matrix(invert_rigid(bend)), sitk.sitkLinear, 0.0)
    files = {"base": d / "base.nii.gz", "scan": d / "bent.nii.gz", "labels": d / "labels.nii.gz",
             "weights": d / "weights.zarr", "registration": d / "bent.json", "skeleton": d / "skeleton.json"}
    write_image(rest_image, files["base"])
    write_image(scan, files["scan"])
    write_image(_like(labels, grid), files["labels"])
    write_weights(weights, files["weights"], chunks=16)
    write_json({"space": SPACE, "base_pose": "rest", "pose": "bent",
                "bones": {b: {"matrix": m.tolist()} for b, m in transforms.items()}}, files["registration"])
    write_json({"space": SPACE, "base_pose": "rest", "root": "a",
                "bones": [{"name": "a", "label": 1, "parent": None}, {"name": "b", "label": 2, "parent": "a"}],
                "joints": [{"name": "b", "parent": "a", "child": "b", "center": center.tolist()}]},
               files["skeleton"])
    return files


def _repose(case: dict[str, Path], out: Path, **kwargs) -> tuple[np.ndarray, dict]:
    stages.repose_scan(**{k: str(v) for k, v in case.items()}, out_image=out / "bent.nii.gz",
                       out_figures=out / "bent.json", threads=2, **kwargs)
    assert not list(out.glob(".*.chunked-*")), "the chunked engine left its temporary stores"
    image = sitk.ReadImage(str(out / "bent.nii.gz"))
    assert image.GetSize() == SIZE and np.allclose(image.GetDirection(), _grid().GetDirection())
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
    assert figures["engine"] == "memory"
    # the chunked engine with the memory engine's warm-start segment (64) gives its result
    chunked, chunked_figures = _repose(case, tmp_path / "chunked", options={"engine": "chunked", "chunks": 64})
    np.testing.assert_allclose(chunked, default, atol=1e-4)
    assert chunked_figures["ssd"] == pytest.approx(figures["ssd"], abs=1e-6)
    assert "only the chunked engine uses it" in caplog.text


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
