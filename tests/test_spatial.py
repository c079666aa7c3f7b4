"""volpipe.spatial: index/physical conversions, rigid matrices, grid compatibility."""

import numpy as np
import pytest
import SimpleITK as sitk

from volpipe.io import InputError
from volpipe.spatial import (
    apply_matrix,
    check_compatible_grids,
    grid_points,
    invert_rigid,
    matrix_from_sitk,
    physical_to_continuous_index,
    rigid_matrix,
    rotation_angle_deg,
    rotation_matrix,
    sitk_from_matrix,
    voxel_points,
)


def _oblique(size=(5, 6, 7), spacing=(0.78, 0.78, 1.0), origin=(-30.0, 12.0, 40.0)):
    img = sitk.Image(size, sitk.sitkFloat32)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    r = rotation_matrix([1, 2, 3], 0.4)
    img.SetDirection(tuple(r.ravel()))
    return img


def test_points_agree_with_simpleitk():
    img = _oblique()
    mask = np.zeros((7, 6, 5), dtype=bool)
    mask[3, 2, 1] = mask[6, 5, 4] = True
    pts = voxel_points(img, mask)
    np.testing.assert_allclose(pts[0], img.TransformIndexToPhysicalPoint((1, 2, 3)), atol=1e-9)
    np.testing.assert_allclose(pts[1], img.TransformIndexToPhysicalPoint((4, 5, 6)), atol=1e-9)
    grid = grid_points(img)
    np.testing.assert_allclose(grid[6, 5, 4], pts[1], atol=1e-9)
    np.testing.assert_allclose(physical_to_continuous_index(img, pts[1]), [4, 5, 6], atol=1e-9)


def test_rigid_round_trips():
    r = rotation_matrix([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    m = rigid_matrix(r, [1, 2, 3], center=[5, 0, 0])
    np.testing.assert_allclose(apply_matrix(m, [5, 0, 0]), [6, 2, 3], atol=1e-12)
    np.testing.assert_allclose(invert_rigid(m) @ m, np.eye(4), atol=1e-12)
    assert rotation_angle_deg(m) == pytest.approx(90.0)
    back = matrix_from_sitk(sitk_from_matrix(m))
    np.testing.assert_allclose(back, m, atol=1e-9)
    versor = sitk.VersorRigid3DTransform()
    versor.SetCenter((1.0, 2.0, 3.0))
    versor.SetRotation((0.0, 0.0, 1.0), 0.3)
    versor.SetTranslation((4.0, 5.0, 6.0))
    p = np.array([7.0, -2.0, 1.5])
    np.testing.assert_allclose(apply_matrix(matrix_from_sitk(versor), p), versor.TransformPoint(tuple(p)), atol=1e-9)


def test_grid_compatibility():
    base = _oblique(size=(40, 40, 30))
    check_compatible_grids(base, _oblique(size=(40, 40, 30), origin=(-29.0, 12.0, 40.0)), what="p")
    with pytest.raises(InputError, match="p2: its field of view overlaps"):
        check_compatible_grids(base, _oblique(size=(40, 40, 30), origin=(500.0, 0.0, 0.0)), what="p2")
    with pytest.raises(InputError, match="p3: voxel spacing"):
        check_compatible_grids(base, _oblique(size=(8, 8, 6), spacing=(4.0, 4.0, 5.0)), what="p3")
