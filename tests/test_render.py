"""Tests of volpipe.render: geometry in physical space, modes, clipping, compositing, VTK agreement."""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import SimpleITK as sitk
from skimage.metrics import structural_similarity

from volpipe.io import InputError
from volpipe.render import (
    TRANSFER_PRESETS,
    Camera,
    TransferFunction,
    prepare_volume,
    project_points,
    render,
    render_vtk,
    transfer_function,
    view_geometry,
    write_movie,
    write_png,
)
from volpipe.spatial import grid_points, rotation_matrix

CENTRE = np.array([12.0, -30.0, 45.0])


def _grid(size, spacing, *, direction=None, centre=CENTRE) -> sitk.Image:
    """An empty float32 grid whose centre voxel sits at ``centre`` (LPS mm)."""
    direction = np.eye(3) if direction is None else direction
    image = sitk.Image([int(v) for v in size], sitk.sitkFloat32)
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetDirection(tuple(float(v) for v in np.asarray(direction).ravel()))
    half = (np.asarray(size) - 1) / 2 * np.asarray(spacing)
    image.SetOrigin(tuple(float(v) for v in centre - np.asarray(direction) @ half))
    return image


def _sampled(grid: sitk.Image, func) -> sitk.Image:
    """``func`` of the physical points (..., 3) sampled on ``grid``."""
    values = func(grid_points(grid)).astype(np.float32)
    out = sitk.GetImageFromArray(values)
    out.CopyInformation(grid)
    return out


def _sphere(radius: float, *, inner: float | None = None, edge_mm: float = 3.0):
    def func(p):
        r = np.linalg.norm(p - CENTRE, axis=-1)
        v = np.clip((radius - r) / edge_mm + 0.5, 0.0, 1.0) * 50.0  # 0..50, 25 at r = radius
        if inner is not None:
            v = v + np.clip((inner - r) / edge_mm + 0.5, 0.0, 1.0) * 50.0  # core up to 100
        return v
    return func


OBLIQUE = rotation_matrix(np.array([1.0, 2.0, 0.5]), np.radians(33.0))

# Opaque above half of a fixed window: a surface exactly at the sphere's edge.
SURFACE = TransferFunction(
    "surface", (0.0, 0.2, 0.3, 1.0), ((1, 1, 1),) * 4, (0.0, 0.0, 1.0, 1.0),
    window=(0.0, 100.0), window_mode="absolute",
)


def _disc_radius_mm(rgba: np.ndarray, pixel_mm: float) -> float:
    area = np.count_nonzero(rgba[..., 3] >= 128)
    return float(np.sqrt(area / np.pi) * pixel_mm)


@pytest.mark.parametrize("azimuth", [0.0, 40.0])
def test_sphere_is_a_disc_of_its_radius_on_any_grid(azimuth):
    cam = Camera(azimuth=azimuth, elevation=25.0, focal_point=tuple(CENTRE), parallel_scale=20.0)
    size = (96, 96)
    pixel_mm = 2 * 20.0 / size[0]
    identity = _sampled(_grid((48, 48, 48), (1.0, 1.0, 1.0)), _sphere(12.0))
    oblique = _sampled(_grid((56, 40, 34), (0.8, 1.1, 1.3), direction=OBLIQUE), _sphere(12.0))
    images = [render(img, camera=cam, transfer=SURFACE, size=size, alpha=True, step_mm=0.25)
              for img in (identity, oblique)]
    for rgba in images:
        assert _disc_radius_mm(rgba, pixel_mm) == pytest.approx(12.0, abs=0.3)
        # the disc is centred where the sphere's centre projects
        rows, cols = np.nonzero(rgba[..., 3] >= 128)
        pixels, _ = project_points(view_geometry(cam, identity), CENTRE[None], size=size)
        col, row = pixels[0]
        assert np.mean(cols) == pytest.approx(col, abs=0.3)
        assert np.mean(rows) == pytest.approx(row, abs=0.3)
    a, b = (im[..., :3].astype(float).mean(axis=-1) for im in images)
    assert np.mean(np.abs(a - b)) < 2.0
    assert structural_similarity(a, b, data_range=255) > 0.95


def test_mip_equals_max_along_axis_aligned_rays():
    rng = np.random.default_rng(7)
    values = rng.uniform(0.0, 1.0, size=(16, 20, 24)).astype(np.float32)  # (z, y, x)
    image = sitk.GetImageFromArray(values)
    image.SetOrigin((3.0, -4.0, 5.0))
    centre = np.asarray(image.TransformContinuousIndexToPhysicalPoint((11.5, 9.5, 7.5)))
    cam = Camera(base_direction=(0.0, 0.0, 1.0), view_up=(0.0, 1.0, 0.0),
                 focal_point=tuple(centre), parallel_scale=10.0, distance=100.0)
    tf = TransferFunction("grey", (0.0, 1.0), ((1, 1, 1),) * 2, (1.0, 1.0), window=(0.0, 1.0),
                          window_mode="absolute")
    mip = render(image, camera=cam, transfer=tf, mode="mip", size=(20, 24), step_mm=0.5)
    # looking down -z with +y up: column j is x = j, row i is y = ny - 1 - i
    expected = np.round(values.max(axis=0)[::-1, :] * 255.0)
    assert np.abs(mip[..., 0].astype(float) - expected).max() <= 1.0
    assert np.array_equal(mip[..., 0], mip[..., 1])


def test_clip_plane_removes_the_half_space_and_shows_the_interior():
    grid = _grid((40, 40, 40), (1.0, 1.0, 1.0))
    image = _sampled(grid, _sphere(15.0, inner=6.0))
    shell_core = TransferFunction(
        "shell-core", (0.0, 0.3, 0.4, 0.6, 0.7, 1.0),
        ((1, 0, 0), (1, 0, 0), (1, 0, 0), (1, 0, 0), (0, 1, 0), (0, 1, 0)),
        (0.0, 0.0, 1.0, 1.0, 1.0, 1.0), window=(0.0, 100.0), window_mode="absolute",
    )
    cam = Camera(focal_point=tuple(CENTRE), parallel_scale=20.0)  # looks along +y, +x is right
    opts = dict(camera=cam, transfer=shell_core, size=(64, 64), shading=False, alpha=True)
    full = render(image, **opts)
    assert full[32, 32, 0] > 200 and full[32, 32, 1] < 30  # the red shell hides the core
    # keep x >= centre: the left half of the image (x < centre) is empty
    half = render(image, clip_plane=(tuple(CENTRE), (1.0, 0.0, 0.0)), **opts)
    assert half[:, :30, 3].max() == 0
    assert half[20:44, 34:50, 3].min() > 250
    # keep the far half (y >= centre): the cut face shows the green core at the centre
    cut = render(image, clip_plane=(tuple(CENTRE), (0.0, 1.0, 0.0)), **opts)
    assert cut[32, 32, 1] > 200 and cut[32, 32, 0] < 30
    assert cut[32, 12, 0] > 200  # the shell's cut ring is still red
    mip = render(image, mode="mip", clip_plane=(tuple(CENTRE), (1.0, 0.0, 0.0)), camera=cam,
                 transfer=shell_core, size=(64, 64))
    assert mip[:, :30].max() == 0 and mip[32, 40, 0] > 0


def test_empty_volume_renders_background():
    image = _grid((20, 20, 20), (1.0, 1.0, 1.0))  # all zeros
    bg = (0.2, 0.4, 0.6)
    for tf in ("mri-skin", "mri-soft-tissue"):
        rgb = render(image, transfer=tf, size=(32, 48), background=bg)
        assert rgb.shape == (32, 48, 3) and rgb.dtype == np.uint8
        assert np.all(rgb == np.round(np.asarray(bg) * 255).astype(np.uint8))


def test_early_termination_changes_little():
    rng = np.random.default_rng(3)
    grid = _grid((40, 40, 40), (1.0, 0.9, 1.1), direction=OBLIQUE)
    noise = sitk.GetImageFromArray(rng.normal(0, 2, size=(40, 40, 40)).astype(np.float32))
    noise.CopyInformation(grid)
    image = _sampled(grid, _sphere(15.0, inner=8.0)) + noise
    cam = Camera(azimuth=20.0, elevation=10.0)
    for tf in ("mri-skin", "mri-soft-tissue"):
        early = render(image, camera=cam, transfer=tf, size=(64, 64), termination=0.99)
        full = render(image, camera=cam, transfer=tf, size=(64, 64), termination=1.0)
        assert np.abs(early.astype(int) - full.astype(int)).max() <= 4


@pytest.mark.parametrize("step", [0.25, 0.5, 1.0])
def test_opacity_is_corrected_for_the_step(step):
    # a uniform slab 10 mm thick along the view: alpha = 1 - (1 - 0.1) ** 10 whatever the step
    values = np.full((10, 30, 30), 1.0, dtype=np.float32)
    image = sitk.GetImageFromArray(np.pad(values, ((1, 1), (0, 0), (0, 0))))
    image.SetOrigin((0.0, 0.0, -1.0))
    tf = TransferFunction("fog", (0.0, 0.5, 1.0), ((1, 1, 1),) * 3, (0.0, 0.1, 0.1),
                          window=(0.0, 1.0), window_mode="absolute")
    cam = Camera(base_direction=(0.0, 0.0, 1.0), view_up=(0.0, 1.0, 0.0), parallel_scale=5.0,
                 focal_point=(14.5, 14.5, 4.5))
    rgba = render(image, camera=cam, transfer=tf, size=(16, 16), step_mm=step, shading=False,
                  alpha=True)
    # the opaque part spans z in [-0.5, 9.5] after trilinear ramps: 10 mm of full opacity
    assert rgba[8, 8, 3] / 255.0 == pytest.approx(1 - 0.9**10, abs=0.03)


def test_perspective_disc_grows_as_the_camera_approaches():
    image = _sampled(_grid((40, 40, 40), (1.0, 1.0, 1.0)), _sphere(10.0))
    radii = []
    for distance in (120.0, 60.0):
        cam = Camera(projection="perspective", fov_deg=30.0, distance=distance,
                     focal_point=tuple(CENTRE))
        rgba = render(image, camera=cam, transfer=SURFACE, size=(128, 128), alpha=True)
        radius_px = np.sqrt(np.count_nonzero(rgba[..., 3] >= 128) / np.pi)
        # the sphere's silhouette subtends asin(R / d) from the camera
        expected = np.tan(np.arcsin(10.0 / distance)) / np.tan(np.radians(15.0)) * 64
        assert radius_px == pytest.approx(expected, rel=0.05)
        radii.append(radius_px)
    assert radii[1] > 1.9 * radii[0]


def test_azimuth_and_elevation_follow_vtk_conventions():
    view = view_geometry(Camera(azimuth=90.0), _grid((10, 10, 10), (1.0, 1.0, 1.0)))
    # from anterior (-y) orbiting 90 deg about +z (up) puts the camera on +x, looking along -x
    np.testing.assert_allclose(view.forward, [-1.0, 0.0, 0.0], atol=1e-12)
    view = view_geometry(Camera(elevation=90.0), _grid((10, 10, 10), (1.0, 1.0, 1.0)))
    np.testing.assert_allclose(view.forward, [0.0, 0.0, -1.0], atol=1e-12)  # camera above


def test_presets_and_transfer_function_checks():
    for name in ("mri-skin", "mri-soft-tissue", "mri-bone", "ct-bone", "ct-soft"):
        table = transfer_function(name).table(256)
        assert table.shape == (256, 4) and table.min() >= 0 and table.max() <= 1
        assert table[0, 3] == 0 and table[-1, 3] > 0
    assert set(TRANSFER_PRESETS) >= {"mri-skin", "ct-bone"}
    with pytest.raises(InputError, match="presets: mri-skin"):
        transfer_function("mri-sparkle")
    with pytest.raises(InputError, match="strictly increasing"):
        TransferFunction("bad", (0.0, 0.0), ((0, 0, 0),) * 2, (0.0, 1.0))
    with pytest.raises(InputError, match="opacities must lie in"):
        TransferFunction("bad", (0.0, 1.0), ((0, 0, 0),) * 2, (0.0, 2.0))


def test_bad_render_arguments():
    image = _grid((8, 8, 8), (1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="mode"):
        render(image, mode="xray")
    with pytest.raises(InputError, match="size"):
        render(image, size=(0, 10))
    with pytest.raises(InputError, match="normal must not be zero"):
        render(image, clip_plane=((0, 0, 0), (0, 0, 0)))
    with pytest.raises(InputError, match="step_mm"):
        render(image, step_mm=-1.0)
    with pytest.raises(InputError, match="projection"):
        Camera(projection="fisheye")
    with pytest.raises(InputError, match="parallel"):
        Camera(view_up=(0, 1, 0))


def test_render_does_not_mutate_its_input():
    image = _sampled(_grid((20, 20, 20), (1.0, 1.0, 1.0)), _sphere(6.0))
    before = sitk.GetArrayFromImage(image).copy()
    render(image, size=(16, 16), clip_plane=(tuple(CENTRE), (1, 0, 0)))
    assert np.array_equal(sitk.GetArrayFromImage(image), before)


def test_write_png_and_movie(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, size=(21, 33, 3), dtype=np.uint8) for _ in range(4)]
    png = write_png(frames[0], tmp_path / "f.png")
    assert np.array_equal(iio.imread(png), frames[0])
    mp4 = tmp_path / "m.mp4"
    written = write_movie(frames, tmp_path / "m.gif", mp4_path=mp4, fps=8)
    assert written == [tmp_path / "m.gif", mp4]
    gif = iio.imread(tmp_path / "m.gif", index=None)
    assert gif.shape[0] == 4 and gif.shape[1:3] == (21, 33)
    assert mp4.stat().st_size > 0
    assert sorted(os.listdir(tmp_path)) == ["f.png", "m.gif", "m.mp4"]  # no partial files
    with pytest.raises(InputError, match="uint8"):
        write_png(np.zeros((4, 4)), tmp_path / "g.png")
    with pytest.raises(InputError, match="no frames"):
        write_movie([], tmp_path / "e.gif")


# ----------------------------------------------------------------------------- VTK agreement
# A render probe in a subprocess: where no OpenGL context can be made (no X server, no EGL, no
# OSMesa) VTK may crash its process instead of raising, which must not take the test run along.
_VTK_PROBE = """
import numpy as np, SimpleITK as sitk
from volpipe.render import render_vtk
image = sitk.GetImageFromArray(np.linspace(0, 100, 512, dtype=np.float32).reshape(8, 8, 8))
rgb, _ = render_vtk(image, size=(8, 8))
assert rgb.shape == (8, 8, 3) and rgb.max() > 0, "blank image"
print("ok")
"""


@functools.cache
def _vtk_setup() -> tuple[dict[str, str], str | None]:
    """Environment under which VTK renders offscreen here, and why it cannot (None: it can).

    Without ``DISPLAY``, VTK's X window would fail first: try EGL, then OSMesa, directly
    (``VTK_DEFAULT_OPENGL_WINDOW``); with one, also VTK's own choice.  Probed once per session.
    """
    try:
        import vtk  # noqa: F401
    except ImportError as exc:
        return {}, f"VTK is not installed ({exc})"
    if os.environ.get("VTK_DEFAULT_OPENGL_WINDOW"):
        candidates = [{}]
    else:
        candidates = [{"VTK_DEFAULT_OPENGL_WINDOW": "vtkEGLRenderWindow"},
                      {"VTK_DEFAULT_OPENGL_WINDOW": "vtkOSOpenGLRenderWindow"}]
        if os.environ.get("DISPLAY"):
            candidates.insert(0, {})
    problems = []
    for extra in candidates:
        try:
            proc = subprocess.run([sys.executable, "-c", _VTK_PROBE], env={**os.environ, **extra},
                                  capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            problems.append(f"{extra or 'default'}: probe timed out")
            continue
        if proc.returncode == 0 and proc.stdout.strip().endswith("ok"):
            return extra, None
        tail = re.sub(r"\x1b\[[0-9;]*m", "", (proc.stderr.strip().splitlines() or ["-"])[-1])
        problems.append(f"{extra or 'default'}: exit {proc.returncode}, {tail}")
    return {}, "VTK cannot render offscreen here: " + "; ".join(problems)


def _vtk_or_skip(monkeypatch):
    env, problem = _vtk_setup()
    if problem:
        pytest.skip(problem)
    for key, value in env.items():
        monkeypatch.setenv(key, value)


@pytest.mark.parametrize(
    ("camera", "transfer", "direction", "mode"),
    [
        (Camera(azimuth=30.0, elevation=20.0), "mri-skin", np.eye(3), "composite"),
        (Camera(azimuth=-50.0, elevation=-10.0, projection="perspective"), "mri-soft-tissue",
         np.eye(3), "composite"),
        (Camera(azimuth=120.0, elevation=35.0), "mri-skin", OBLIQUE, "composite"),
        (Camera(azimuth=70.0, elevation=-25.0), "mri-bone", OBLIQUE, "mip"),
    ],
)
def test_matches_vtk_fixed_point_ray_cast(camera, transfer, direction, mode, monkeypatch):
    _vtk_or_skip(monkeypatch)
    rng = np.random.default_rng(11)
    grid = _grid((48, 40, 36), (0.9, 1.0, 1.2), direction=direction)

    def body(p):
        q = (p - CENTRE) / np.array([16.0, 12.0, 14.0])
        r = np.linalg.norm(q, axis=-1)
        ridges = 15.0 * np.sin(p[..., 0] / 3.0) ** 2
        return np.clip((1.0 - r) * 8.0, 0.0, 1.0) * (60.0 + ridges)

    image = _sampled(grid, body)
    noise = sitk.GetImageFromArray(rng.normal(0, 1.0, size=(36, 40, 48)).astype(np.float32))
    noise.CopyInformation(grid)
    image = image + noise
    size = (96, 112)
    ours = render(image, camera=camera, transfer=transfer, mode=mode, size=size)
    ref, _ = render_vtk(image, camera=camera, transfer=transfer, mode=mode, size=size)
    grey = [im.astype(float).mean(axis=-1) for im in (ours, ref)]
    assert grey[0].std() > 5.0  # a picture, not a blank frame
    assert structural_similarity(grey[0], grey[1], data_range=255) >= 0.9


def test_prepared_volume_renders_the_same_and_checks_input():
    image = _sampled(_grid((30, 26, 22), (1.0, 1.2, 0.9), direction=OBLIQUE), _sphere(8.0, inner=4.0))
    volume = prepare_volume(image)
    for mode in ("composite", "mip"):
        for cam in (Camera(azimuth=10.0), Camera(azimuth=70.0, projection="perspective")):
            direct = render(image, camera=cam, mode=mode, size=(40, 40))
            again = render(volume, camera=cam, mode=mode, size=(40, 40))
            assert np.array_equal(direct, again)
    labels = sitk.Cast(image > 25.0, sitk.sitkUInt8)  # integer images are rendered as float
    assert render(labels, transfer="mri-skin", size=(24, 24)).max() > 0
    with pytest.raises(InputError, match="SimpleITK image"):
        prepare_volume(np.zeros((4, 4, 4)))


SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
KNEE = SHARED / "knee-mri-2poses" / "dataT.nii.gz"


@pytest.mark.skipif(not KNEE.exists(), reason="shared knee MRI not present")
@pytest.mark.parametrize("transfer", ["mri-skin", "mri-soft-tissue"])
def test_real_knee_mri_matches_vtk(transfer, monkeypatch):
    _vtk_or_skip(monkeypatch)
    from volpipe.io import read_image

    image = read_image(KNEE, what="knee MRI")
    camera = Camera(azimuth=30.0, elevation=20.0, projection="perspective")
    ours = render(image, camera=camera, transfer=transfer, size=(128, 128))
    ref, _ = render_vtk(image, camera=camera, transfer=transfer, size=(128, 128))
    assert ours.mean() > 5.0  # the knee is there
    grey = [im.astype(float).mean(axis=-1) for im in (ours, ref)]
    assert structural_similarity(grey[0], grey[1], data_range=255) >= 0.9


def test_cut_face_is_lit_as_the_clipping_plane():
    rng = np.random.default_rng(5)
    grid = _grid((40, 40, 40), (1.0, 1.0, 1.0))
    noise = sitk.GetImageFromArray(rng.normal(0, 3.0, size=(40, 40, 40)).astype(np.float32))
    noise.CopyInformation(grid)
    image = _sampled(grid, _sphere(15.0)) + noise
    cam = Camera(azimuth=25.0, elevation=15.0, focal_point=tuple(CENTRE), parallel_scale=20.0)
    forward = view_geometry(cam, image).forward
    cut = render(image, camera=cam, transfer=SURFACE, size=(64, 64),
                 clip_plane=(tuple(CENTRE), tuple(forward)))
    face = cut[24:40, 24:40].astype(float).mean(axis=-1)
    assert face.mean() > 100 and face.std() < 1.0  # a flat cut, facing the headlight
    whole = render(image, camera=cam, transfer=SURFACE, size=(64, 64))
    assert whole[24:40, 24:40].astype(float).mean(axis=-1).std() > face.std()


def test_block_ranges_bound_every_trilinear_sample():
    # empty-space skipping is exact only if each block's range covers the voxels its samples read
    rng = np.random.default_rng(9)
    values = rng.normal(size=(13, 18, 23)).astype(np.float32)
    volume = prepare_volume(sitk.GetImageFromArray(values))
    block = volume.block_size
    for bz, by, bx in np.ndindex(volume.block_min.shape):
        patch = values[bz * block:(bz + 1) * block + 1, by * block:(by + 1) * block + 1,
                       bx * block:(bx + 1) * block + 1]
        assert volume.block_min[bz, by, bx] == patch.min()
        assert volume.block_max[bz, by, bx] == patch.max()
    assert volume.block_min.shape == tuple(-(-(n - 1) // block) for n in values.shape)
