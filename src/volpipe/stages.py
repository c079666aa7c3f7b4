"""The pipeline's stages at the level of files: read the inputs, run the algorithm, write the outputs.

Each function here is one Snakemake rule's job, callable from Python or from the ``volpipe``
command as well as from the workflow (``workflow/scripts/*.py`` hand the rule's named inputs,
outputs and params to :func:`run_from_snakemake`).  Every output is written atomically, and every
output file is in the project's public contract (README, "Outputs").
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from volpipe.io import SPACE, InputError, read_image, read_json, write_image, write_json

__all__ = [
    "logging_to",
    "run_from_snakemake",
    "make_phantom",
    "segment_bones",
    "align_model",
    "describe_bones",
    "register_pose",
    "fit_joints",
    "compute_weights",
    "repose_scan",
    "DEFORM_ENGINES",
    "render_animation",
    "write_provenance",
]

log = logging.getLogger("volpipe")

PathLike = str | os.PathLike[str]


# ----------------------------------------------------------------------------- plumbing
@contextlib.contextmanager
def logging_to(path: PathLike | None, *, level: int = logging.INFO) -> Iterator[logging.Logger]:
    """Send volpipe's log records to ``path`` (and stderr) for the duration of the block."""
    root = logging.getLogger()
    handlers: list[logging.Handler] = [logging.StreamHandler()]
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(path, mode="w"))
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    old_level = root.level
    for h in handlers:
        h.setFormatter(fmt)
        root.addHandler(h)
    root.setLevel(level)
    try:
        yield log
    except InputError as exc:
        log.error("%s", exc)
        raise
    except Exception:
        log.exception("stage failed")
        raise
    finally:
        for h in handlers:
            root.removeHandler(h)
            h.close()
        root.setLevel(old_level)


def _plain(value: Any, *, keep_list: bool) -> Any:
    if isinstance(value, str):
        return value
    if isinstance(value, Sequence):
        items = [str(v) for v in value]
        if keep_list:
            return items
        if not items:
            return None
        if len(items) == 1:
            return items[0]
        return items
    return value


def run_from_snakemake(smk: Any, stage: Callable[..., Any], *, lists: Sequence[str] = (),
                       extra: Mapping[str, Any] | None = None) -> Any:
    """Call ``stage`` with a Snakemake job's named inputs, outputs (``out_<name>``) and params.

    Parameters
    ----------
    smk : snakemake.script.Snakemake
        The ``snakemake`` object of a ``script:`` rule.
    stage : callable
        One of this module's stage functions.
    lists : sequence of str
        Named inputs that stay lists even with one element (e.g. ``registrations``).
    extra : mapping, optional
        More keyword arguments of ``stage`` that are not rule params, because they say where or
        how a job runs, not what it computes (params rerun a job when they change), e.g. the
        address of a dask scheduler.
    """
    kwargs: dict[str, Any] = {}
    for name, value in smk.input.items():
        kwargs[name] = _plain(value, keep_list=name in lists)
    for name, value in smk.output.items():
        kwargs[f"out_{name}"] = _plain(value, keep_list=False)
    for name, value in smk.params.items():
        kwargs[name] = dict(value) if isinstance(value, Mapping) else value
    kwargs["threads"] = smk.threads
    kwargs.update(extra or {})
    with logging_to(smk.log[0] if smk.log else None):
        start = time.perf_counter()
        result = stage(**_accepted(stage, kwargs))
        log.info("%s finished in %.1f s", stage.__name__, time.perf_counter() - start)
    return result


def _pin_threads(threads: int) -> None:
    """Pin the thread counts that could change results (ITK) or oversubscribe (numba)."""
    import SimpleITK as sitk

    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(max(1, int(threads)))
    try:
        import numba

        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    except ImportError:  # pragma: no cover - numba is a dependency
        pass


def _accepted(stage: Callable[..., Any], kwargs: Mapping[str, Any]) -> dict[str, Any]:
    import inspect

    params = inspect.signature(stage).parameters
    return {k: v for k, v in kwargs.items() if k in params}


# ----------------------------------------------------------------------------- stage 0: phantom
def make_phantom(*, out_dir: PathLike, preset: str = "small", seed: int = 0, n_poses: int = 5,
                 voxel_scale: float = 1.0, snr: float | None = 20.0, bias: float = 0.15) -> None:
    """Write a synthetic phantom subject (scans, skeleton, landmarks, seeds, truth) to ``out_dir``.

    ``voxel_scale`` (voxels that many times the preset's), ``snr`` (None: noise-free) and
    ``bias`` are :func:`volpipe.phantom.make_phantom`'s.
    """
    from volpipe import phantom

    log.info("building the %r phantom, seed %d, %d poses, voxel scale %g, SNR %s, bias %g", preset, seed, n_poses,
             voxel_scale, "none" if snr is None else f"{snr:g}", bias)
    ph = phantom.make_phantom(preset, seed=seed, n_poses=n_poses, voxel_scale=voxel_scale, snr=snr, bias=bias)
    phantom.write_phantom(ph, out_dir)
    log.info("wrote %s", out_dir)


# ----------------------------------------------------------------------------- stage 1: bones
def segment_bones(
    *,
    base: PathLike,
    skeleton: PathLike,
    out_labels: PathLike,
    seeds: PathLike | None = None,
    bone_labels: PathLike | None = None,
    method: str = "graphcut",
) -> None:
    """Bone label map of the base pose: the user's label map if given, else a seeded segmentation."""
    from volpipe import segment
    from volpipe.skeleton import read_skeleton

    image = read_image(base, what="base pose scan")
    skel = read_skeleton(skeleton)
    if bone_labels:
        labels, messages = segment.import_label_map(bone_labels, image, skel)
        for message in messages:
            log.info("%s", message)
    elif seeds:
        points = segment.read_seeds(seeds, skel, image=image)
        log.info("segmenting %d bones by %s from %s", len(skel.bones), method, seeds)
        labels = segment.segment_bones(image, skel, points, method=method)
    else:
        raise InputError(f"no bone label map and no seeds to segment {base}")
    from volpipe.bones import bone_summaries

    bone_summaries(labels, skel)  # raises, naming the bone, if a bone has no voxels
    write_image(labels, out_labels)


def describe_bones(*, labels: PathLike, skeleton: PathLike, out_bones: PathLike) -> None:
    """Per bone: a marching-cubes surface (PLY, mm) and ``bones.json`` (voxels, centroid, OBB)."""
    import SimpleITK as sitk

    from volpipe.bones import bone_summaries, bone_surface
    from volpipe.io import atomic_path, write_ply
    from volpipe.skeleton import read_skeleton

    skel = read_skeleton(skeleton)
    label_image = read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16)
    summaries = bone_summaries(label_image, skel)
    with atomic_path(out_bones, directory=True) as tmp:
        tmp.mkdir()
        for bone in skel.names:
            vertices, faces = bone_surface(label_image, skel.bone(bone).label)
            write_ply(vertices, faces, tmp / f"{bone}.ply")
            log.info("%s: %d voxels, surface of %d triangles", bone, summaries[bone]["voxels"], len(faces))
        write_json({"space": SPACE, "bones": summaries}, tmp / "bones.json")


def _read_summaries(bones_dir: PathLike) -> dict[str, dict[str, Any]]:
    return read_json(Path(bones_dir) / "bones.json", what="bone summary")["bones"]


# ----------------------------------------------------------------------------- stage 2: registration
def register_pose(
    *,
    base: PathLike,
    scan: PathLike,
    labels: PathLike,
    skeleton: PathLike,
    out_registration: PathLike,
    base_pose: str,
    pose: str,
    options: Mapping[str, Any] | None = None,
) -> None:
    """Rigid registration of every bone from the base pose to ``pose``; writes the pose's JSON."""
    import SimpleITK as sitk

    from volpipe import register
    from volpipe.skeleton import read_skeleton
    from volpipe.spatial import check_compatible_grids

    opts = dict(options or {})
    threads = int(opts.pop("threads", 1))
    _pin_threads(threads)
    skel = read_skeleton(skeleton)
    if pose == base_pose:
        record = {
            "space": SPACE,
            "base_pose": base_pose,
            "pose": pose,
            "bones": {
                b: {"matrix": np.eye(4), "metric": 0.0, "initial_metric": 0.0, "ok": True, "reason": ""}
                for b in skel.names
            },
        }
        write_json(record, out_registration)
        return
    base_image = read_image(base, what=f"base pose {base_pose!r} scan")
    pose_image = read_image(scan, what=f"pose {pose!r} scan")
    check_compatible_grids(base_image, pose_image, what=f"pose {pose!r} scan {scan}")
    label_image = read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16)
    results = register.register_pose(base_image, pose_image, label_image, skel, **opts)
    for bone, res in results.items():
        level = logging.INFO if res.ok else logging.WARNING
        log.log(level, "%s -> %s: metric %.4g (from %.4g)%s", bone, pose, res.metric,
                res.initial_metric, "" if res.ok else f" FAILED CHECK: {res.reason}")
    write_json(register.registration_record(results, base_pose=base_pose, pose=pose), out_registration)


# ----------------------------------------------------------------------------- stage 3: joints
def fit_joints(
    *,
    registrations: Sequence[PathLike],
    bones: PathLike,
    skeleton: PathLike,
    out_skeleton: PathLike,
    base_pose: str,
    labels: PathLike | None = None,
    options: Mapping[str, Any] | None = None,
) -> None:
    """Fit every joint's centre (and axis) over the poses; writes ``skeleton.json``.

    With the label map, each joint's prior (the point a hinge's centre is taken closest to) is
    the centre of the parent's articular head on the child's axis (``register.joint_pivot``).
    """
    from volpipe import joints
    from volpipe.skeleton import read_skeleton

    skel = read_skeleton(skeleton)
    transforms: dict[str, dict[str, np.ndarray]] = {}
    for path in registrations:
        record = read_json(path, what="registration file")
        pose = record["pose"]
        transforms[pose] = {}
        for bone, entry in record["bones"].items():
            if not entry.get("ok", True):
                log.warning("not using %s in pose %s for joint fitting: %s", bone, pose, entry.get("reason"))
                continue
            transforms[pose][bone] = np.asarray(entry["matrix"], dtype=float)
    priors = None
    if labels:
        import SimpleITK as sitk

        priors = _joint_priors(read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16), skel)
    result = joints.fit_joints(skel, transforms, _read_summaries(bones), base_pose=base_pose,
                               priors=priors, **dict(options or {}))
    for joint in result["joints"]:
        log.info("%s: %s, centre %s, residual %.3f mm", joint["name"], joint["kind"],
                 np.round(joint["center"], 2).tolist(), joint["residual_mm"])
    write_json(result, out_skeleton)


def _joint_priors(label_image: Any, skel: Any) -> dict[str, np.ndarray]:
    """Each joint's centre prior: the centre of the parent's articular head on the child's axis
    (``register.joint_pivot``), from the base label map."""
    from volpipe.register import joint_pivot

    return {j.name: joint_pivot(label_image, skel.bone(j.parent).label, skel.bone(j.child).label)
            for j in skel.joints}


# ----------------------------------------------------------------------------- stage 4: weights
def align_model(
    *,
    base: PathLike,
    bones: PathLike,
    skeleton: PathLike,
    joints: PathLike,
    out_mesh: PathLike,
    out_surface: PathLike,
    out_alignment: PathLike,
    landmarks: PathLike | None = None,
) -> None:
    """The paper's surface chain: generic skinned model -> NNLS surface weights -> aligned to the scan.

    The built-in hand model's weights are fitted to its example poses (non-negative least squares),
    the model is warped onto the scan's skin by a thin-plate-spline from landmark pairs (the
    subject's landmark file, completed by landmarks proposed from the bones) and projected onto
    the skin.  Writes the aligned mesh (PLY, mm), its vertices with their weights (``.npz``,
    columns in skeleton order) and the alignment figures (JSON).  A subject whose bones are not
    the built-in model's gets an alignment record saying so and empty surface features: its
    weights then come from the bones alone.
    """
    from volpipe import align, segment, skinning
    from volpipe.handmodel import builtin_hand_model
    from volpipe.io import atomic_path, read_markups, write_ply
    from volpipe.skeleton import read_skeleton
    from volpipe.spatial import physical_to_continuous_index

    skel = read_skeleton(skeleton)
    image = read_image(base, what="base pose scan")
    if landmarks:
        user = read_markups(landmarks, what="landmark file")
        size = np.array(image.GetSize())
        for name, pts in user.items():
            idx = physical_to_continuous_index(image, pts)
            if np.any(idx < -0.5) or np.any(idx > size - 0.5):
                raise InputError(
                    f"landmark file {landmarks}: landmark {name!r} at {np.round(pts, 1).tolist()} mm "
                    "is outside the base scan"
                )
    model = builtin_hand_model()
    record: dict[str, Any] = {"space": SPACE, "model": model.source, "used": False}
    missing = sorted(set(skel.names) - set(model.bone_names))
    vertices = np.zeros((0, 3))
    faces = np.zeros((0, 3), dtype=np.int64)
    surface_weights = np.zeros((0, len(skel.names)))
    if missing:
        record["reason"] = (f"the subject's bones {missing} are not in the built-in hand model; "
                            "weights come from the bones alone")
        log.info("%s", record["reason"])
        if landmarks:
            log.warning("landmark file %s is not used: %s", landmarks, record["reason"])
    else:
        start = time.perf_counter()
        fitted = skinning.fit_weights(model.rest_vertices, model.posed_vertices, model.pose_transforms)
        rmse = skinning.reconstruction_rmse(model.rest_vertices, fitted, model.pose_transforms,
                                            model.posed_vertices)
        body = segment.body_mask(image)
        scan_points = align.scan_landmarks(body, landmarks_file=landmarks,
                                           summaries=_read_summaries(bones),
                                           joints=read_json(joints, what="skeleton.json"))
        if landmarks:
            align.match_landmarks(model.landmarks, read_markups(landmarks, what="landmark file"))
        result = align.align_model(model.rest_vertices, model.faces, model.landmarks, scan_points, body)
        vertices, faces = result.vertices, result.faces
        surface_weights = skinning.reorder_weights(fitted, model.bone_names, skel.names)
        record.update({
            "used": True,
            "example_poses": model.n_poses, "fit_rmse_mm": rmse,
            "landmarks": list(result.landmark_names),
            "landmarks_from": "file and proposals" if landmarks else "proposals",
            "landmark_residual_mm": result.landmark_residual_mm,
            "tps_mean_distance_mm": result.tps_mean_distance_mm,
            "flipped_fraction": result.flipped_fraction,
            "mean_distance_mm": result.mean_distance_mm, "max_distance_mm": result.max_distance_mm,
            "mean_distance_voxels": result.mean_distance_voxels,
            "max_distance_voxels": result.max_distance_voxels,
        })
        log.info("model aligned in %.1f s: mean %.2f voxels to the skin (max %.2f), %d landmarks",
                 time.perf_counter() - start, result.mean_distance_voxels,
                 result.max_distance_voxels, len(result.landmark_names))
    write_ply(vertices, faces, out_mesh)
    with atomic_path(out_surface) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, points=vertices, weights=surface_weights, bones=np.array(skel.names))
    write_json(record, out_alignment)


def compute_weights(
    *,
    base: PathLike,
    labels: PathLike,
    skeleton: PathLike,
    out_weights: PathLike,
    surface: PathLike | None = None,
    scans: Sequence[PathLike] = (),
    registrations: Sequence[PathLike] = (),
    options: Mapping[str, Any] | None = None,
    threads: int = 1,
) -> None:
    """Per-voxel skinning weights on the base grid; writes ``weights.zarr``.

    The features are the bones (one-hot) and, where :func:`align_model` aligned a skinned
    model, its vertices carrying their surface weights (``surface``, a ``.npz``).  With
    ``options["sharpness"]`` ``"auto"`` (the default) the weights are sharpened by the power
    that best reposes the base scan onto the other scanned poses
    (:func:`volpipe.weights.calibrate_sharpness`; ``scans`` and ``registrations`` in the same
    pose order, the base pose and poses with a failed bone registration skipped); a number
    sets the power.
    """
    import SimpleITK as sitk

    from volpipe import segment, weights
    from volpipe.skeleton import read_skeleton

    opts = dict(options or {})
    _pin_threads(threads)
    skel = read_skeleton(skeleton)
    image = read_image(base, what="base pose scan")
    label_image = read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16)
    body = segment.body_mask(image)
    result = _computed_weights(label_image, body, skel, surface, opts)
    sharpness = opts.get("sharpness", "auto")
    extra: dict[str, Any] = {"contacts": opts.get("contacts", "separate")}
    if sharpness == "auto":
        poses = _calibration_poses(scans, registrations)
        if poses:
            power, scores = weights.calibrate_sharpness(image, result, poses, body=body)
            extra["sharpness_calibration"] = {"criterion": "mean smoothed NCC over the other poses",
                                              "poses": len(poses),
                                              "scores": {f"{c:g}": v for c, v in scores.items()}}
            log.info("sharpness calibrated on %d poses: %g (mean smoothed NCC %s)", len(poses), power,
                     ", ".join(f"{c:g}: {v:.4f}" for c, v in scores.items()))
        else:
            power = 1.0
            log.info("no other scanned pose to calibrate the sharpness on: weights left as computed")
    else:
        try:
            power = float(sharpness)
        except (TypeError, ValueError):
            raise InputError(f"config weights/sharpness: {sharpness!r} is neither 'auto' nor a number >= 1") from None
    result = weights.sharpen_weights(result, power)
    weights.write_weights(result, out_weights, chunks=int(opts.get("chunk", 64)), extra_attrs=extra)


def _computed_weights(label_image: Any, body: Any, skel: Any, surface: PathLike | None,
                      options: Mapping[str, Any]) -> Any:
    """The weights as the config's ``weights`` section computes them, before sharpening: from the
    bones and, where ``surface`` (:func:`align_model`'s ``.npz``) holds a skinned model's
    vertices, their surface weights."""
    from volpipe import weights

    method = options.get("method", "harmonic")
    points = values = None
    if surface:
        with np.load(surface) as data:
            if len(data["points"]):
                points, values = data["points"], data["weights"]
    log.info("computing %s weights for %d bones%s", method, len(skel.bones),
             f" with {len(points)} surface features" if points is not None else " from the bones alone")
    return weights.compute_weights(label_image, body, skel, method=method, surface_points=points,
                                   surface_weights=values, max_influences=int(options.get("max_influences", 4)),
                                   contacts=options.get("contacts", "separate"))


def _calibration_poses(scans: Sequence[PathLike], registrations: Sequence[PathLike]) -> list[tuple[Any, Any]]:
    """(scan, bone transforms) of every pose but the base whose bones all registered."""
    if len(scans) != len(registrations):
        raise InputError(f"compute_weights: {len(scans)} pose scans but {len(registrations)} registration files")
    poses = []
    for scan, registration in zip(scans, registrations, strict=True):
        transforms, record = _registration_transforms(registration)
        if record.get("pose") == record.get("base_pose"):
            continue
        failed = [b for b, e in record["bones"].items() if not e.get("ok", True)]
        if failed:
            log.warning("pose %s left out of the sharpness calibration: registration failed for %s",
                        record.get("pose"), ", ".join(failed))
            continue
        poses.append((read_image(scan, what=f"pose {record.get('pose')!r} scan"), transforms))
    return poses


# ----------------------------------------------------------------------------- stage 5: volume SSD
def _deform_method(options: Mapping[str, Any]) -> str:
    """The config's ``deform/method`` (``scan`` by default), checked."""
    from volpipe import deform

    method = str(options.get("method", "scan"))
    if method not in deform.METHODS:
        raise InputError(f"config deform/method: {method!r} is not one of {list(deform.METHODS)}")
    return method


def _registration_transforms(path: PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    record = read_json(path, what="registration file")
    return {b: np.asarray(e["matrix"], dtype=float) for b, e in record["bones"].items()}, record


DEFORM_ENGINES = ("memory", "chunked")
"""Engines of :func:`repose_scan`: :func:`volpipe.deform.deform_volume` in memory, or
:func:`volpipe.deform.deform_chunked` block by block through dask."""


def _ssd_chunked(base_image: Any, body: Any, weights: PathLike, transforms: Mapping[str, np.ndarray],
                 reference: Any, *, blend: str, method: str, chunks: int | None, scheduler: str | None, out_image: Path,
                 threads: int, default: float) -> tuple[Any, Any]:
    """The volume SSD by :func:`volpipe.deform.deform_chunked`, in a temporary folder beside ``out_image``.

    The folder is ``.<out_image name>.chunked-<random>``, removed at the end; one left by a killed
    run of the same output (Snakemake runs one job per output at a time) is removed first.
    The base scan (with its ``body`` mask as label image) goes to an OME-Zarr store there, chunked
    at the edge of the tiles that the blocks read (:func:`volpipe.deform.chunk_edges`; ``chunks``
    None: the method's default); ``weights`` is the rule's ``weights.zarr``.
    Without ``scheduler`` dask's threaded scheduler runs the blocks on ``threads`` threads; with
    it, the workers of the dask distributed scheduler at that address do (they must see
    ``work_dir`` and ``weights`` at the same paths).  Returns the reposed image and valid mask.
    """
    import shutil
    import tempfile

    import dask

    from volpipe import deform

    work_dir = out_image.parent
    prefix = f".{out_image.name}.chunked-"
    work_dir.mkdir(parents=True, exist_ok=True)
    for stale in sorted(work_dir.glob(prefix + "*")):
        log.info("removing %s, left by an interrupted run", stale)
        shutil.rmtree(stale, ignore_errors=True)
    with tempfile.TemporaryDirectory(prefix=prefix, dir=work_dir) as tmp_name:
        tmp = Path(tmp_name).resolve()
        chunks, tile = deform.chunk_edges(method, chunks=chunks)
        rest = deform.write_volume_zarr(base_image, tmp / "rest.zarr", chunks=tile, body=body)
        args = (rest, Path(weights).resolve(), transforms, tmp / "reposed.zarr")
        options = {"chunks": chunks, "reference": reference, "blend": blend, "default": default, "method": method}
        if scheduler:
            from distributed import Client

            try:
                client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"config deform/scheduler: no dask scheduler answers at {scheduler!r} "
                                 f"({type(exc).__name__}: {exc})") from exc
            with client:
                log.info("chunked volume SSD (%d-voxel blocks) on the dask scheduler at %s (%d workers)",
                         chunks, scheduler, len(client.scheduler_info().get("workers", {})))
                out = deform.deform_chunked(*args, scheduler=client, **options)
        else:
            log.info("chunked volume SSD (%d-voxel blocks) on dask's threaded scheduler, %d threads",
                     chunks, threads)
            with dask.config.set(num_workers=max(1, int(threads))):
                out = deform.deform_chunked(*args, **options)
        image = deform.read_volume_zarr(out)
        valid = deform.read_volume_zarr(out, array="labels/valid/0")
    return image, valid


def repose_scan(
    *,
    base: PathLike,
    scan: PathLike,
    labels: PathLike,
    weights: PathLike,
    registration: PathLike,
    skeleton: PathLike,
    out_image: PathLike,
    out_figures: PathLike,
    out_valid: PathLike | None = None,
    true_labels: PathLike | None = None,
    options: Mapping[str, Any] | None = None,
    scheduler: str | None = None,
    threads: int = 1,
) -> None:
    """Deform the base scan with a pose's registered bone transforms and compare with that scan.

    Writes the reposed volume, its mask of voxels with a pre-image, and ``reposed/<pose>.json``:
    agreement figures of the volume SSD and, beside them, of a piecewise-rigid baseline computed
    in the same run.  Voxels without a pre-image hold the base scan's air level
    (:func:`volpipe.segment.air_level`, recorded as ``background``), in both.

    Parameters
    ----------
    base, scan, labels, weights, registration, skeleton : path-like
        Base scan, the pose's scan, base label map, ``weights.zarr``, the pose's registration
        JSON and ``skeleton.json``.
    out_image, out_figures : path-like
        Reposed NIfTI and figures JSON.
    out_valid : path-like, optional
        Mask NIfTI (uint8, the scan's grid) of the reposed voxels with a pre-image: 1 where the
        volume SSD found one, 0 where it did not (there the reposed volume holds the air level).
    true_labels : path-like, optional
        True label map of the pose (phantoms), for bone Dice: both methods move the base label
        map by :data:`volpipe.deform.BONE_LABEL_INTERPOLATION` (signed distance).
    options : mapping, optional
        The config's ``deform`` section: ``blend`` (linear | dq), ``method`` (scan | fixed-point:
        how either engine finds the pre-images; see :func:`volpipe.deform.deform_volume`),
        ``engine`` (memory | chunked; see :data:`DEFORM_ENGINES`) and ``chunks`` (block edge of
        the chunked engine, by default 128 for the scan and 64 for the fixed point, whose
        warm-start segment it also is).  Both engines run
        either method and agree: the scan to float rounding, the fixed point voxel for voxel with
        ``chunks: 64``, the memory engine's segment; the moved labels follow the image's method.
    scheduler : str, optional
        Address of a dask distributed scheduler for the chunked engine (the config's
        ``deform/scheduler``); it changes where the blocks run, never the result.
    threads : int
        Threads (numba, ITK, dask's threaded scheduler).

    Raises
    ------
    InputError
        For an unknown engine or a scheduler that does not answer.
    """
    import SimpleITK as sitk

    from volpipe import deform, evaluate, segment
    from volpipe import weights as weights_mod

    opts = dict(options or {})
    engine = str(opts.get("engine", "memory"))
    if engine not in DEFORM_ENGINES:
        raise InputError(f"config deform/engine: {engine!r} is not one of {list(DEFORM_ENGINES)}")
    if scheduler and engine != "chunked":
        log.warning("config deform/scheduler %r is ignored: only the chunked engine uses it (engine: %s)",
                    scheduler, engine)
    blend = opts.get("blend", "linear")
    method = _deform_method(opts)
    _pin_threads(threads)
    skel_json = read_json(skeleton, what="skeleton.json")
    transforms, record = _registration_transforms(registration)
    base_image = read_image(base, what="base pose scan")
    scan_image = read_image(scan, what=f"pose {record['pose']!r} scan")
    label_image = read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16)
    voxel_weights = weights_mod.read_weights(weights)
    truth = (read_image(true_labels, what="true label map", pixel_type=sitk.sitkUInt16)
             if true_labels else None)
    from volpipe.skeleton import skeleton_from_records

    skel = skeleton_from_records(skel_json["bones"], source=str(skeleton))
    from volpipe.spatial import apply_matrix

    centers_pose = np.array([apply_matrix(transforms[j["parent"]], np.asarray(j["center"], dtype=float))
                             for j in skel_json["joints"]])  # each joint centre carried by its parent

    body = segment.body_mask(base_image)  # the weights stage's mask: tissue wins over air in folds
    background = segment.air_level(base_image, body)  # what voxels without a pre-image hold

    bones_moved = dict(labels=label_image, label_interpolation=deform.BONE_LABEL_INTERPOLATION)

    def ssd() -> Any:
        if engine == "memory":  # the labels at the volume's own pre-images
            return deform.deform_volume(base_image, voxel_weights, transforms, reference=scan_image, blend=blend,
                                        body=body, default=background, method=method, **bones_moved)
        image, valid = _ssd_chunked(base_image, body, weights, transforms, scan_image, blend=blend, method=method,
                                    chunks=opts.get("chunks"), scheduler=scheduler,
                                    out_image=Path(out_image), threads=threads, default=background)
        moved_labels = deform.deform_labels(label_image, voxel_weights, transforms, reference=scan_image,
                                            blend=blend, body=body, method=method,
                                            interpolation=deform.BONE_LABEL_INTERPOLATION)
        return deform.Deformed(image=image, valid=valid, labels=moved_labels)

    figures: dict[str, Any] = {}
    for name, run in (
        ("ssd", ssd),
        ("piecewise_rigid", lambda: deform.piecewise_rigid(base_image, voxel_weights, transforms,
                                                            reference=scan_image, default=background, body=body,
                                                            **bones_moved)),
    ):
        start = time.perf_counter()
        result = run()
        seconds = time.perf_counter() - start
        figs = evaluate.compare_to_scan(result.image, scan_image, valid=result.valid,
                                        reposed_labels=result.labels, true_labels=truth,
                                        skeleton=skel, joint_centers=centers_pose)
        figures[name] = figs  # timings go to the log only: data files must be reproducible
        log.info("%s (%.1f s): %s", name, seconds, {k: v for k, v in figs.items() if not isinstance(v, dict)})
        if name == "ssd":
            write_image(sitk.Cast(result.image, sitk.sitkFloat32), out_image)
            if out_valid is not None:
                write_image(result.valid, out_valid)  # uint8: 1 with a pre-image, 0 without
    write_json({"space": SPACE, "base_pose": record["base_pose"], "pose": record["pose"],
                "blend": blend, "engine": engine, "method": method, "background": background, **figures},
               out_figures)


def leave_one_out(
    *,
    base: PathLike,
    scans: Sequence[PathLike],
    labels: PathLike,
    bones: PathLike,
    skeleton: PathLike,
    registrations: Sequence[PathLike],
    out_figures: PathLike,
    base_pose: str,
    surface: PathLike | None = None,
    true_labels: Sequence[PathLike] = (),
    weights_options: Mapping[str, Any] | None = None,
    joint_options: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    threads: int = 1,
) -> None:
    """Leave-one-pose-out validation (:func:`volpipe.validation.leave_one_pose_out`); writes
    ``validation/leave-one-out.json``.

    Parameters
    ----------
    base, labels, bones, skeleton : path-like
        Base scan, base label map, the ``bones`` folder and the skeleton file.
    scans, registrations : sequence of path-like
        Every pose's scan and registration JSON, in the same order (the base pose's among them).
    out_figures : path-like
        The JSON written.
    base_pose : str
        The base pose.
    surface : path-like, optional
        :func:`align_model`'s surface weights (``.npz``), as :func:`compute_weights` reads them.
    true_labels : sequence of path-like
        True label maps of the poses (phantoms), each named ``labels-<pose>.nii.gz``, for bone Dice.
    weights_options, joint_options : mapping, optional
        The config's ``weights`` and ``joints`` sections: the weights are computed as
        :func:`compute_weights` computes them, then sharpened by a power calibrated without the
        left-out pose; the joints are fitted as :func:`fit_joints` fits them.
    options : mapping, optional
        The config's ``deform`` section (``blend`` and ``method``; the deformation runs in memory).
    threads : int
        Threads (numba, ITK).
    """
    import SimpleITK as sitk

    from volpipe import segment, validation
    from volpipe.skeleton import read_skeleton

    opts = dict(options or {})
    method = _deform_method(opts)
    if len(scans) != len(registrations):
        raise InputError(f"leave_one_out: {len(scans)} pose scans but {len(registrations)} registration files")
    _pin_threads(threads)
    skel = read_skeleton(skeleton)
    image = read_image(base, what="base pose scan")
    label_image = read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16)
    body = segment.body_mask(image)
    records, scan_images = {}, {}
    for scan, registration in zip(scans, registrations, strict=True):
        record = read_json(registration, what="registration file")
        records[record["pose"]] = record["bones"]
        scan_images[record["pose"]] = read_image(scan, what=f"pose {record['pose']!r} scan")
    truth = {}
    for path in true_labels:
        name = Path(path).name
        if not (name.startswith("labels-") and name.endswith(".nii.gz")):
            raise InputError(f"leave_one_out: true label map {path} is not named labels-<pose>.nii.gz")
        truth[name[len("labels-"):-len(".nii.gz")]] = read_image(path, what="true label map",
                                                                  pixel_type=sitk.sitkUInt16)
    priors = _joint_priors(label_image, skel)
    computed = _computed_weights(label_image, body, skel, surface, dict(weights_options or {}))
    result = validation.leave_one_pose_out(
        image, scan_images, label_image, skel, _read_summaries(bones), records, computed, base_pose=base_pose,
        body=body, priors=priors, true_labels=truth, joint_options=joint_options,
        blend=opts.get("blend", "linear"), method=method, background=segment.air_level(image, body))
    for pose, reason in result["skipped"].items():
        log.warning("pose %s not left out: %s", pose, reason)
    write_json({**result, "blend": opts.get("blend", "linear"), "method": method}, out_figures)


# ----------------------------------------------------------------------------- stage 6: rendering
def render_animation(
    *,
    base: PathLike,
    weights: PathLike,
    skeleton: PathLike,
    animation: PathLike,
    out_frames: PathLike,
    out_movie: PathLike,
    deform: Mapping[str, Any] | None = None,
    render: Mapping[str, Any] | None = None,
    threads: int = 1,
) -> None:
    """Pose the base volume along an animation's keyframes and render every frame and the movie."""
    from volpipe import animation as animation_mod
    from volpipe import deform as deform_mod
    from volpipe import kinematics, segment
    from volpipe import render as render_mod
    from volpipe import weights as weights_mod
    from volpipe.io import atomic_path

    deform_opts = dict(deform or {})
    render_opts = dict(render or {})
    _pin_threads(threads)
    skel_json = read_json(skeleton, what="skeleton.json")
    anim = animation_mod.read_animation(animation, skel_json,
                                        out_of_limits=render_opts.get("out_of_limits", "clamp"))
    base_image = read_image(base, what="base pose scan")
    body = segment.body_mask(base_image)  # the weights stage's mask: tissue wins over air in folds
    background = segment.air_level(base_image, body)  # as repose_scan: what voxels without a pre-image hold
    voxel_weights = weights_mod.read_weights(weights)
    frames = []
    rotations = animation_mod.sample_rotations(anim, skel_json)
    size = tuple(int(v) for v in render_opts.get("size", (256, 256)))
    with atomic_path(out_frames, directory=True) as tmp:
        tmp.mkdir()
        for i, frame_rotations in enumerate(rotations):
            transforms = kinematics.pose_bones(skel_json, frame_rotations)
            posed = deform_mod.deform_volume(base_image, voxel_weights, transforms,
                                             blend=deform_opts.get("blend", "linear"), body=body,
                                             default=background, method=deform_opts.get("method", "scan"))
            rgb = render_mod.render(posed.image, camera=anim.camera, size=size,
                                    transfer=anim.transfer or render_opts.get("transfer", "mri-skin"),
                                    mode=render_opts.get("mode", "composite"), clip_plane=anim.clip_plane)
            render_mod.write_png(rgb, tmp / f"frame-{i:04d}.png")
            frames.append(rgb)
            log.info("frame %d/%d rendered", i + 1, len(rotations))
    mp4 = Path(out_movie).with_suffix(".mp4") if render_opts.get("mp4") else None
    render_mod.write_movie(frames, out_movie, mp4_path=mp4, fps=float(render_opts.get("fps", 12)))


# ----------------------------------------------------------------------------- provenance
_CORE_PACKAGES = ("volpipe", "snakemake", "numpy", "scipy", "SimpleITK", "scikit-image", "zarr",
                  "numba", "dask", "distributed", "PyMaxflow", "pyamg", "pygltflib", "imageio",
                  "matplotlib", "PyYAML", "jsonschema")


def write_provenance(*, out_provenance: PathLike, config: str | Mapping[str, Any] = "{}") -> None:
    """Write the resolved config and the versions of volpipe, Snakemake and the core libraries.

    Holds no timestamp, so that rerunning with the same inputs and software gives the same bytes.
    """
    import json
    import platform
    from importlib import metadata

    resolved = json.loads(config) if isinstance(config, str) else dict(config)
    versions = {}
    for name in _CORE_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    write_json({"space": SPACE, "config": resolved, "versions": versions,
                "python": platform.python_version(), "platform": platform.platform(terse=True)},
               out_provenance)


# ----------------------------------------------------------------------------- QC figures
def plot_segmentation(*, base: PathLike, labels: PathLike, skeleton: PathLike, out_figure: PathLike) -> None:
    """Bone label contours over three orthogonal base-pose slices."""
    import SimpleITK as sitk

    from volpipe import report
    from volpipe.skeleton import read_skeleton

    skel = read_skeleton(skeleton)
    report.segmentation_overlay(read_image(base, what="base pose scan"),
                                read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16),
                                out_figure, names={b.label: b.name for b in skel.bones})


def plot_registration(*, base: PathLike, scan: PathLike, labels: PathLike, skeleton: PathLike,
                      registration: PathLike, out_figure: PathLike) -> None:
    """The pose scan over the base scan before and after each bone's registration."""
    import SimpleITK as sitk

    from volpipe import report
    from volpipe.skeleton import read_skeleton

    transforms, record = _registration_transforms(registration)
    report.registration_overlay(
        read_image(base, what="base pose scan"), read_image(scan, what="pose scan"), out_figure,
        transforms=transforms,
        labels=read_image(labels, what="bone label map", pixel_type=sitk.sitkUInt16),
        bone_labels=read_skeleton(skeleton).labels,
        title=f"registration {record['base_pose']} -> {record['pose']}")


def plot_skeleton(*, base: PathLike, skeleton: PathLike, out_figure: PathLike) -> None:
    """The fitted joint centres and axes drawn over a rendering of the base scan."""
    from volpipe import report

    report.skeleton_overlay(read_image(base, what="base pose scan"),
                            read_json(skeleton, what="skeleton.json"), out_figure)


def plot_weights(*, base: PathLike, weights: PathLike, out_figure: PathLike) -> None:
    """Weight maps of a few bones on a base-pose slice."""
    from volpipe import report
    from volpipe.weights import read_weights

    report.weight_maps(read_image(base, what="base pose scan"), read_weights(weights), out_figure)


def plot_reposed(*, image: PathLike, scan: PathLike, figures: PathLike, out_figure: PathLike,
                 valid: PathLike | None = None) -> None:
    """Reposed volume minus the scan of that pose, with the agreement figures in the title and the
    voxels without a pre-image (``valid``: the reposed volume's mask) outlined."""
    from volpipe import report

    record = read_json(figures, what="reposed figures")
    mask = read_image(valid, what="reposed valid mask") if valid else None
    report.difference_image(read_image(image, what="reposed volume"), read_image(scan, what="pose scan"),
                            out_figure, figures=record.get("ssd"), valid=mask,
                            title=f"reposed {record['base_pose']} -> {record['pose']} vs scan")


def plot_leave_one_out(*, figures: PathLike, out_figure: PathLike) -> None:
    """The leave-one-pose-out figures (``validation/leave-one-out.json``) as a chart."""
    from volpipe import report

    report.leave_one_out_chart(read_json(figures, what="leave-one-out figures"), out_figure)


def plot_animation(*, frames: PathLike, out_figure: PathLike) -> None:
    """A montage of sample frames of an animation."""
    import imageio.v3 as iio

    from volpipe import report

    paths = sorted(Path(frames).glob("frame-*.png"))
    if not paths:
        raise InputError(f"no frames in {frames}")
    report.frame_montage([iio.imread(p) for p in paths], out_figure, title=Path(frames).name)
