"""A synthetic MRI hand phantom in several poses, with its ground truth.

The hand is a palm and three fingers (index, middle, ring) of three phalanges: ten rigid bones.
Every bone is a capsule (the palm: a flattened rounded box with three metacarpal heads).  Each
joint's centre of rotation is the centre of the parent's distal hemispherical end; the child's
capsule starts ``r_parent + gap + r_child`` from it, so the cartilage gap between the bones stays
constant under any flexion up to 90 degrees and the bones never touch.

Image model (T1-like): dark cortical shell, marrow textured in each bone's own frame (moves rigidly
with the bone), cartilage in the joint gaps, fat and muscle, a thin skin layer, dark air, a smooth
multiplicative bias field fixed in scanner space, and Rician noise.

Soft tissue is not linear-blend skinned: the skin surface is a smooth union (polynomial smooth
minimum) of per-bone soft-tissue shapes posed with each bone, so flexed joints get smooth creases
and bulges; the soft-tissue texture is sampled at a rest-space point obtained by dual-quaternion
blending of the bones' pose-to-base transforms, with weights from the distance to each posed bone.

Poses: the base pose (``pose0``) has a mild natural flexion; every other pose draws absolute
flexions inside the joint limits (MCP 0-70, PIP 0-80, DIP 0-50 degrees; one strongly flexed and,
from three poses on, one nearly straight pose per joint, so that every joint spans >= 30 degrees),
MCP abductions within +-12 degrees of the base (reduced if two fingers' bones would come within
1 mm), and a global rigid motion of the whole hand (<= 5 degrees about the hand's centre, <= 4 mm),
shrunk where needed so that the hand stays >= 3 mm inside the field of view.  The hand (a right
hand) is tilted by a few degrees against the grid axes.  The noise standard deviation is the mean
noise-free soft-tissue signal of the base pose divided by ``snr``.  Every random draw comes from
``numpy.random.default_rng([seed, stream])``; nothing uses global state.

Conventions: physical space is LPS mm; the grid has anisotropic voxels (0.78, 0.78, 1.0) mm
(times ``voxel_scale``, which changes the voxel count, not the hand), an oblique direction matrix
and a non-zero origin.  A 4x4 transform maps a base-pose physical point
to the same material point in another pose.  Joint angles are relative to the base pose, in the
joint frame of :mod:`volpipe.joints` / :mod:`volpipe.kinematics`: axes ``f`` (flexion, positive
towards the palm), ``a`` (abduction, MCP ball joints only) and ``t`` (twist, along the child
bone, always 0 here) with ``f x a = t``; the child's rotation relative to its parent, about the
joint centre in base-pose space, is ``R(f, flexion) @ R(a, abduction) @ R(t, twist)``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import SimpleITK as sitk

from volpipe.io import SPACE, InputError, write_image, write_json, write_markups
from volpipe.skeleton import Bone, Skeleton, write_skeleton
from volpipe.spatial import (
    apply_matrix,
    index_to_physical_matrix,
    invert_rigid,
    rotation_matrix,
)

__all__ = ["PRESETS", "Phantom", "make_phantom", "write_phantom", "main"]

PRESETS: dict[str, tuple[int, int, int]] = {"small": (96, 96, 64), "paper": (255, 255, 100)}
"""Grid sizes (x, y, z) of the presets."""

SPACING = (0.78, 0.78, 1.0)
FINGERS = ("index", "middle", "ring")
PHALANGES = ("proximal", "middle", "distal")

# Absolute joint limits (degrees): flexion per joint type, MCP abduction relative to the base pose.
_FLEXION_LIMITS = {"mcp": (0.0, 70.0), "pip": (0.0, 80.0), "dip": (0.0, 50.0)}
_BASE_FLEXION = {"mcp": 12.0, "pip": 15.0, "dip": 8.0}
_ABDUCTION_LIMIT = 12.0
_MAX_ROTATION_DEG = 5.0
_MAX_TRANSLATION_MM = 4.0
_FOV_MARGIN_MM = 3.0
_MIN_CLEARANCE_MM = 1.0  # between bones that do not share a joint

_CONVENTION = (
    "angles in degrees relative to the base pose; the child's rotation relative to its parent, "
    "about 'center' in base-pose space, is R(frame.flexion, flexion) @ R(frame.abduction, "
    "abduction) @ R(frame.twist, twist); flexion is positive towards the palm, frame.twist runs "
    "along the child bone, frame.flexion x frame.abduction = frame.twist"
)

# Noise-free T1-like intensities.
_INTENSITY = {
    "skin": 0.70,
    "fat": 0.88,
    "muscle": 0.42,
    "cartilage": 0.50,
    "cortex": 0.07,
    "marrow": 0.76,
}
_CORTEX_MM = 0.7
_SKIN_MM = 0.6
_EDGE_MM = 0.6  # width of the partial-volume ramp at tissue boundaries
_SLAB = 16  # z slices processed at once


# ============================================================================ public types
@dataclass(frozen=True)
class Phantom:
    """A synthetic hand scanned in several poses, with its ground truth.

    Attributes
    ----------
    base_pose : str
        The pose that transforms start from (``"pose0"``).
    images : dict of str to SimpleITK.Image
        Pose id -> float32 MRI-like scan; ids ``"pose0"`` .. ``"pose{N-1}"``.
    labels : dict of str to SimpleITK.Image
        Pose id -> uint8 bone label map of that pose (voxel centre inside the bone).
    body : dict of str to SimpleITK.Image
        Pose id -> uint8 body mask (1 inside the skin).
    skeleton : volpipe.skeleton.Skeleton
        Ten bones: ``palm`` (root, label 1) and ``<finger>_<phalanx>``.
    transforms : dict of str to dict of str to ndarray of shape (4, 4)
        Pose -> bone -> base-pose-to-pose rigid matrix (LPS mm); identity for the base pose.
    joints : list of dict
        ``{name, parent, child, center, axis, kind, frame}``; ``center`` (3,) in the base pose
        (LPS mm), ``kind`` ``"ball"`` (MCP) or ``"hinge"``, ``axis`` the hinge axis (``None`` for
        ball joints), ``frame`` ``{"flexion", "abduction", "twist"}`` unit axes (3,).
    angles : dict of str to dict of str to dict of str to float
        Pose -> joint -> ``{"flexion", "abduction", "twist"}`` degrees relative to the base pose.
    landmarks : dict of str to ndarray of shape (3,)
        Named skin points of the base pose.
    seeds : dict of str to ndarray of shape (N, 3)
        Bone name or ``"background"`` -> points inside that bone / outside every bone (base pose).
    """

    base_pose: str
    images: dict[str, sitk.Image]
    labels: dict[str, sitk.Image]
    body: dict[str, sitk.Image]
    skeleton: Skeleton
    transforms: dict[str, dict[str, np.ndarray]]
    joints: list[dict]
    angles: dict[str, dict[str, dict[str, float]]]
    landmarks: dict[str, np.ndarray]
    seeds: dict[str, np.ndarray]


# ============================================================================ shapes (SDFs)
def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points (N, 3) to the segment a-b."""
    a = a.astype(points.dtype)
    ab = b.astype(points.dtype) - a
    rel = points - a
    t = np.clip(_dot(rel, ab) / (ab @ ab), 0.0, 1.0)
    rel -= t[:, None] * ab
    return np.sqrt(_dot(rel, rel))


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (N, 3) with (N, 3) or (3,), without BLAS (fast for thin arrays)."""
    v = np.broadcast_to(v, u.shape)
    return u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1] + u[:, 2] * v[:, 2]


def _rounded_box_sdf(points: np.ndarray, center: np.ndarray, half: np.ndarray, rounding: float) -> np.ndarray:
    """Signed distance (N,) to a box of half extents ``half`` with edges rounded by ``rounding``."""
    q = np.abs(points - center.astype(points.dtype)) - (half - rounding).astype(points.dtype)
    pos = np.maximum(q, 0.0)
    outside = np.sqrt(_dot(pos, pos))
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside - rounding


class _Shape(Protocol):
    """A solid given by its signed distance in its own (bone-local) coordinates, mm."""

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points (N, 3); negative inside."""
        ...

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (lo, hi), each (3,)."""
        ...

    def envelope(self, pad: float) -> np.ndarray:
        """Points (M, 3) whose convex hull covers the solid grown by ``pad``."""
        ...


@dataclass(frozen=True)
class _Capsule:
    """Points within ``radius`` of the segment a-b (local coordinates)."""

    a: np.ndarray
    b: np.ndarray
    radius: float

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return _segment_distance(points, self.a, self.b) - self.radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.minimum(self.a, self.b) - self.radius, np.maximum(self.a, self.b) + self.radius

    def envelope(self, pad: float) -> np.ndarray:
        return np.concatenate([c + (self.radius + pad) * _SPHERE for c in (self.a, self.b)])


@dataclass(frozen=True)
class _RoundedBox:
    center: np.ndarray
    half: np.ndarray
    rounding: float

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return _rounded_box_sdf(points, self.center, self.half, self.rounding)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.center - self.half, self.center + self.half

    def envelope(self, pad: float) -> np.ndarray:
        inner = self.half - self.rounding
        corners = [self.center + inner * (2 * np.array(s) - 1) for s in np.ndindex(2, 2, 2)]
        return np.concatenate([c + (self.rounding + pad) * _SPHERE for c in corners])


@dataclass(frozen=True)
class _Union:
    """Hard union of shapes."""

    parts: tuple[_Shape, ...]

    def sdf(self, points: np.ndarray) -> np.ndarray:
        return np.min([p.sdf(points) for p in self.parts], axis=0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(p.bounds() for p in self.parts), strict=True)
        return np.min(lo, axis=0), np.max(hi, axis=0)

    def envelope(self, pad: float) -> np.ndarray:
        return np.concatenate([p.envelope(pad) for p in self.parts])


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# Directions for convex envelopes, inflated so that their bounding boxes cover the spheres.
_SPHERE = _fibonacci_sphere(200) * 1.02


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two distance fields (blend radius ``k``)."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


# ============================================================================ texture
@dataclass(frozen=True)
class _Texture:
    """Band-limited random field: a sum of random plane waves, unit variance, exact anywhere."""

    wavevectors: np.ndarray  # (M, 3) rad/mm
    phases: np.ndarray  # (M,)

    @classmethod
    def random(cls, rng: np.random.Generator, *, wavelengths: tuple[float, float], n: int = 24) -> _Texture:
        directions = rng.normal(size=(n, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        lam = rng.uniform(*wavelengths, size=n)
        return cls(directions * (2 * np.pi / lam)[:, None], rng.uniform(0, 2 * np.pi, size=n))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float32)
        k = self.wavevectors.astype(np.float32)
        phase = p[:, :1] * k[:, 0] + p[:, 1:2] * k[:, 1] + p[:, 2:3] * k[:, 2]
        phase += self.phases.astype(np.float32)
        return np.cos(phase).sum(axis=1) * np.float32(math.sqrt(2.0 / len(self.phases)))


# ============================================================================ anatomy
@dataclass(frozen=True)
class _BoneModel:
    name: str
    label: int
    parent: str | None
    joint: str | None
    joint_kind: str | None  # "mcp" | "pip" | "dip"
    shape: _Shape  # the bone, in its local frame
    soft: _Shape  # its soft-tissue shape, in the same frame
    head_radius: float  # radius of the distal hemispherical end (joint surface for children)
    rest: np.ndarray  # (4, 4) parent-local -> bone-local offset at zero angles (K)
    axis_points: np.ndarray  # (P, 3) local points well inside the bone (seeds)
    texture: _Texture


@dataclass(frozen=True)
class _Anatomy:
    bones: tuple[_BoneModel, ...]
    smooth_k: float
    weight_sigma: float
    gap: float
    soft_margin: float  # thinnest soft tissue over a bone (mm)
    muscle_depth: float  # depth under the skin (mm) where fat gives way to muscle
    soft_texture: tuple[_Texture, _Texture]  # fat, muscle

    def bone(self, name: str) -> _BoneModel:
        return next(b for b in self.bones if b.name == name)


def _scales(size: tuple[int, int, int]) -> tuple[float, float, float]:
    """Length, radius and soft-tissue scale factors for a preset grid of ``size`` voxels of
    :data:`SPACING` (the hand is sized by the preset's field of view, whatever the voxel size)."""
    fov = np.asarray(size) * np.asarray(SPACING)
    s_len = float(np.clip(min(fov[0] / 74.88, fov[1] / 74.88, fov[2] / 45.0), 1.0, 2.2))
    return s_len, min(1.0 + 0.3 * (s_len - 1.0), 1.35), 1.0 + 0.4 * (s_len - 1.0)


def _make_anatomy(size: tuple[int, int, int], rng: np.random.Generator) -> _Anatomy:
    """The hand at zero joint angles, in the hand frame (x across, y along the fingers, z dorsal)."""
    s_len, s_r, s_t = _scales(size)
    gap = 1.5 * (1.0 + 0.2 * (s_len - 1.0))
    jitter = rng.uniform(0.95, 1.03, size=(3, 4))  # per finger: 3 phalanx lengths, radius (^0.3)
    r_meta = 2.8 * s_r
    finger_x = np.array([-11.0, 0.0, 11.0]) * s_r * (1.0 + 0.15 * (s_len - 1.0))
    mcp_y = np.array([8.5, 9.5, 8.0]) * s_len
    splay = np.radians([5.0, 0.0, -5.0])
    seg_len = {"index": (8.0, 4.5, 3.0), "middle": (9.0, 5.0, 3.5), "ring": (8.0, 4.5, 3.0)}
    radii = np.array([2.6, 2.5, 2.4]) * s_r
    t_soft = 2.4 * s_t
    t_palm_dorsal, t_palm_palmar = 2.6 * s_t, 4.5 * s_t

    bones: list[_BoneModel] = []
    # ---- palm: flattened rounded box + three metacarpals ending in hemispherical heads
    box_lo = np.array([finger_x[0] - 2.0 * s_r, -7.5 * s_len, -3.2 * s_r])
    box_hi = np.array([finger_x[2] + 2.0 * s_r, 5.0 * s_len, 3.2 * s_r])
    box = _RoundedBox((box_lo + box_hi) / 2, (box_hi - box_lo) / 2, 2.5 * s_r)
    metacarpals = tuple(
        _Capsule(np.array([x, box_hi[1] - 4.0 * s_len, 0.0]), np.array([x, y, 0.0]), r_meta)
        for x, y in zip(finger_x, mcp_y, strict=True)
    )
    soft_lo = np.array([finger_x[0] - radii[0] - t_soft, box_lo[1] - 3.0 * s_t, -3.2 * s_r - t_palm_palmar])
    soft_hi = np.array([finger_x[2] + radii[0] + t_soft, mcp_y.max() + 1.5 * s_len, 3.2 * s_r + t_palm_dorsal])
    palm_soft = _RoundedBox((soft_lo + soft_hi) / 2, (soft_hi - soft_lo) / 2, 4.5 * s_t)
    palm_seeds = [np.array([x, y, 0.0]) for x in np.linspace(box_lo[0] + 4, box_hi[0] - 4, 4)
                  for y in np.linspace(box_lo[1] + 3, box_hi[1] - 3, 3)]
    palm_seeds += [m.b for m in metacarpals]
    bones.append(_BoneModel(
        "palm", 1, None, None, None, _Union((box, *metacarpals)), palm_soft, r_meta, np.eye(4),
        np.array(palm_seeds), _Texture.random(rng, wavelengths=(1.8 * s_r, 4.0 * s_r)),
    ))
    label = 2
    for f, finger in enumerate(FINGERS):
        parent, parent_head = "palm", r_meta
        offset = np.eye(4)
        offset[:3, :3] = rotation_matrix(np.array([0.0, 0.0, 1.0]), splay[f])
        offset[:3, 3] = [finger_x[f], mcp_y[f], 0.0]
        for p, phalanx in enumerate(PHALANGES):
            r = radii[p] * jitter[f, 3] ** 0.3
            length = seg_len[finger][p] * s_len * jitter[f, p]
            y0 = parent_head + gap + r
            y1 = y0 + length
            shape = _Capsule(np.array([0.0, y0, 0.0]), np.array([0.0, y1, 0.0]), r)
            soft = _Capsule(np.zeros(3), np.array([0.0, y1, 0.0]), r + t_soft)
            kind = ("mcp", "pip", "dip")[p]
            axis_pts = np.stack([np.zeros(7), np.linspace(y0, y1, 7), np.zeros(7)], axis=1)
            bones.append(_BoneModel(
                f"{finger}_{phalanx}", label, parent, f"{finger}_{kind}", kind, shape, soft, r,
                offset, axis_pts, _Texture.random(rng, wavelengths=(1.8 * s_r, 4.0 * s_r)),
            ))
            label += 1
            parent, parent_head = f"{finger}_{phalanx}", r
            offset = np.eye(4)
            offset[1, 3] = y1
    fat = _Texture.random(rng, wavelengths=(2.0 * s_t, 6.0 * s_t), n=24)
    muscle = _Texture.random(rng, wavelengths=(1.2 * s_t, 4.0 * s_t), n=24)
    return _Anatomy(tuple(bones), 3.5 * s_t, 2.0 * s_t, gap, min(t_soft, t_palm_dorsal), 2.5 * s_t,
                    (fat, muscle))


def _skeleton(anatomy: _Anatomy) -> Skeleton:
    return Skeleton(
        tuple(Bone(b.name, b.label, b.parent, b.joint) for b in anatomy.bones), source="phantom"
    )


# ============================================================================ kinematics
def _joint_rotation(kind: str, flexion: float, abduction: float) -> np.ndarray:
    """4x4 local rotation about the joint centre: R(-x, flexion) @ R(z, abduction) (degrees).

    Flexion turns the bone's long axis (+y) towards the palm (-z); abduction, about the bone's own
    dorsal axis, only for MCP joints.
    """
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(np.array([-1.0, 0.0, 0.0]), math.radians(flexion))
    if kind == "mcp":
        m[:3, :3] = m[:3, :3] @ rotation_matrix(np.array([0.0, 0.0, 1.0]), math.radians(abduction))
    return m


def _forward(anatomy: _Anatomy, flexion: dict[str, float], abduction: dict[str, float]) -> dict[str, np.ndarray]:
    """Bone-local -> hand-frame 4x4 matrices for absolute joint angles (degrees)."""
    frames: dict[str, np.ndarray] = {}
    for b in anatomy.bones:
        if b.parent is None:
            frames[b.name] = np.eye(4)
            continue
        rot = _joint_rotation(b.joint_kind, flexion[b.joint], abduction.get(b.joint, 0.0))
        frames[b.name] = frames[b.parent] @ b.rest @ rot
    return frames


def _sample_flexions(rng: np.random.Generator, anatomy: _Anatomy, n_poses: int) -> list[dict[str, float]]:
    """Absolute flexion per pose and joint; every joint spans >= 30 degrees across the poses."""
    joints = [b for b in anatomy.bones if b.joint is not None]
    base = {b.joint: _BASE_FLEXION[b.joint_kind] + float(rng.uniform(-3, 3)) for b in joints}
    poses = [base] + [{} for _ in range(n_poses - 1)]
    for b in joints:
        lo, hi = _FLEXION_LIMITS[b.joint_kind]
        span = hi - lo
        values = rng.uniform(lo, hi, size=n_poses - 1)
        order = rng.permutation(n_poses - 1)
        values[order[0]] = hi - 0.15 * span * rng.uniform()  # a strongly flexed pose
        if n_poses > 2:
            values[order[1]] = lo + 0.15 * span * rng.uniform()  # an extended pose
        for k in range(1, n_poses):
            poses[k][b.joint] = float(values[k - 1])
    return poses


def _sample_abductions(rng: np.random.Generator, anatomy: _Anatomy, n_poses: int) -> list[dict[str, float]]:
    mcps = [b.joint for b in anatomy.bones if b.joint_kind == "mcp"]
    out = [dict.fromkeys(mcps, 0.0)]
    for _ in range(n_poses - 1):
        out.append({j: float(rng.uniform(-_ABDUCTION_LIMIT, _ABDUCTION_LIMIT)) for j in mcps})
    return out


def _min_clearance(anatomy: _Anatomy, frames: dict[str, np.ndarray]) -> float:
    """Smallest surface distance (mm) between bones that do not share a joint."""
    best = np.inf
    for a in anatomy.bones:
        inv_a = invert_rigid(frames[a.name])
        for b in anatomy.bones:
            if b is a or b.parent == a.name or a.parent == b.name or not isinstance(b.shape, _Capsule):
                continue
            t = np.linspace(0.0, 1.0, 25)[:, None]
            axis = b.shape.a + t * (b.shape.b - b.shape.a)
            pts = apply_matrix(inv_a @ frames[b.name], axis)
            best = min(best, float(a.shape.sdf(pts).min() - b.shape.radius))
    return best


# ============================================================================ grid and placement
def _grid(size: tuple[int, int, int], rng: np.random.Generator, *,
          spacing: tuple[float, float, float] = SPACING) -> sitk.Image:
    """An empty float32 grid with anisotropic spacing, oblique direction and non-zero origin."""
    ax = math.radians(rng.uniform(10, 20)) * rng.choice([-1, 1])
    az = math.radians(rng.uniform(10, 20)) * rng.choice([-1, 1])
    direction = rotation_matrix(np.array([0.0, 0.0, 1.0]), az) @ rotation_matrix(np.array([1.0, 0.0, 0.0]), ax)
    origin = rng.uniform(20, 60, size=3) * rng.choice([-1, 1], size=3)
    image = sitk.Image([int(v) for v in size], sitk.sitkFloat32)
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetDirection(tuple(float(v) for v in direction.ravel()))
    image.SetOrigin(tuple(float(v) for v in origin))
    return image


def _envelope_points(anatomy: _Anatomy, frames: dict[str, np.ndarray]) -> np.ndarray:
    """Points whose bounding box, in any orientation, covers the body of the pose ``frames``.

    The body lies within the union of the soft-tissue shapes grown by the smooth union's
    fillet (at most ``k / 4`` where two shapes meet); the image's partial-volume ramp adds half
    its width.
    """
    pad = 0.25 * anatomy.smooth_k + 0.5 * _EDGE_MM
    return np.concatenate([apply_matrix(frames[b.name], b.soft.envelope(pad)) for b in anatomy.bones])


def _place(
    anatomy: _Anatomy, grid: sitk.Image, hand_frames: list[dict[str, np.ndarray]], rng: np.random.Generator
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Hand-to-physical placement and per-pose global motions keeping the hand inside the grid.

    Returns
    -------
    placement : ndarray of shape (4, 4)
        Hand frame -> base-pose physical space.
    motions : list of ndarray of shape (4, 4)
        Per pose, a rigid motion of physical space (identity for the base pose).
    """
    to_phys = index_to_physical_matrix(grid)
    direction = np.array(grid.GetDirection()).reshape(3, 3)
    size = np.array(grid.GetSize(), dtype=float)
    half_fov = (size - 1) * np.asarray(grid.GetSpacing()) / 2
    center_phys = apply_matrix(to_phys, (size - 1) / 2)
    limit = half_fov - _FOV_MARGIN_MM
    hulls = [_envelope_points(anatomy, f) for f in hand_frames]
    allpts = np.concatenate(hulls)
    for attempt in range(21):  # a random tilt of the hand against the grid axes, up to 6 degrees
        scale = 1.0 - attempt / 20.0
        tilt = rotation_matrix(rng.normal(size=3), math.radians(scale * rng.uniform(2.0, 6.0)))
        tilted = allpts @ tilt.T
        lo, hi = tilted.min(axis=0), tilted.max(axis=0)
        if np.all((hi - lo) / 2 <= limit - 0.5):  # leave room for the global motions
            break
    else:
        raise RuntimeError("phantom: the hand does not fit in the field of view")
    mid = (lo + hi) / 2
    placement = np.eye(4)
    placement[:3, :3] = direction @ tilt
    placement[:3, 3] = center_phys - direction @ mid
    motions = [np.eye(4)]
    for k in range(1, len(hand_frames)):
        hull = apply_matrix(placement, hulls[k])
        pivot = hull.mean(axis=0)
        for attempt in range(300):
            scale = 1.0 - attempt / 400.0  # smaller motions when large ones do not fit
            axis = rng.normal(size=3)
            angle = math.radians(scale * rng.uniform(1.0, _MAX_ROTATION_DEG))
            shift = rng.normal(size=3)
            shift *= scale * rng.uniform(0.5, _MAX_TRANSLATION_MM) / np.linalg.norm(shift)
            m = np.eye(4)
            m[:3, :3] = rotation_matrix(axis, angle)
            m[:3, 3] = pivot - m[:3, :3] @ pivot + shift
            grid_coords = (apply_matrix(m, hull) - center_phys) @ direction
            if np.all(np.abs(grid_coords) <= limit):
                break
        else:
            raise RuntimeError("phantom: no global motion keeps the hand inside the field of view")
        motions.append(m)
    return placement, motions


# ============================================================================ dual quaternions
def _quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation matrix."""
    t = np.trace(r)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def _dual_quaternion(matrix: np.ndarray) -> np.ndarray:
    """Unit dual quaternion (8,) = (real, dual) of a rigid 4x4 matrix."""
    qr = _quaternion(matrix[:3, :3])
    t = np.concatenate([[0.0], matrix[:3, 3]])
    return np.concatenate([qr, 0.5 * _qmul(t, qr)])


def _dqb_apply(blend: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply blended (unnormalised) dual quaternions (N, 8) to points (N, 3)."""
    norm = np.linalg.norm(blend[:, :4], axis=1, keepdims=True)
    qr = blend[:, :4] / np.maximum(norm, 1e-12)
    qd = blend[:, 4:] / np.maximum(norm, 1e-12)
    conj = qr * np.array([1.0, -1.0, -1.0, -1.0], dtype=qr.dtype)
    t = 2.0 * _qmul(qd, conj)[:, 1:]
    w, v = qr[:, :1], qr[:, 1:]
    rotated = points + 2.0 * np.cross(v, np.cross(v, points) + w * points)
    return rotated + t


# ============================================================================ rendering
def _transform32(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine matrix to float32 points (N, 3), in float32 (no BLAS: thin arrays)."""
    m = matrix.astype(np.float32)
    x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
    return x * m[:3, 0] + y * m[:3, 1] + z * m[:3, 2] + m[:3, 3]


def _frac(sdf: np.ndarray) -> np.ndarray:
    """Partial-volume inside fraction from a signed distance."""
    return np.clip(0.5 - sdf / _EDGE_MM, 0.0, 1.0).astype(np.float32)


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _render_pose(
    anatomy: _Anatomy,
    grid: sitk.Image,
    frames: dict[str, np.ndarray],
    to_base: dict[str, np.ndarray],
    centres: dict[str, tuple[np.ndarray, float]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free intensity, bone labels and body mask of one pose, arrays of shape (Z, Y, X).

    Parameters
    ----------
    frames : bone -> (4, 4) bone-local -> pose physical.
    to_base : bone -> (4, 4) pose physical -> base physical (for the soft-tissue texture).
    centres : joint -> (centre in pose physical, cartilage radius).
    """
    nx, ny, nz = grid.GetSize()
    to_phys = index_to_physical_matrix(grid)
    to_index = np.linalg.inv(to_phys)
    image = np.zeros((nz, ny, nx), np.float32)
    labels = np.zeros((nz, ny, nx), np.uint8)
    body = np.zeros((nz, ny, nx), np.uint8)
    size = np.array([nx, ny, nz])
    # cover the smooth union's fillets and the blending weights (3 sigma from the bone surface)
    pad = max(3.0 * anatomy.weight_sigma - anatomy.soft_margin, 0.5 * anatomy.smooth_k + _EDGE_MM) + 0.5

    def box(lo: np.ndarray, hi: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        idx = apply_matrix(to_index @ frame, corners)
        return (np.clip(np.floor(idx.min(axis=0)), 0, size).astype(int),
                np.clip(np.ceil(idx.max(axis=0)) + 1, 0, size).astype(int))

    bone_boxes = {}
    for b in anatomy.bones:
        lo, hi = b.soft.bounds()
        bone_boxes[b.name] = box(lo - pad, hi + pad, frames[b.name])
    joint_boxes = {j: box(c - r - 1, c + r + 1, np.eye(4)) for j, (c, r) in centres.items()}
    dqs = {b.name: _dual_quaternion(to_base[b.name]) for b in anatomy.bones}
    for b in anatomy.bones:  # consistent quaternion hemisphere along the tree
        if b.parent is not None and dqs[b.name][:4] @ dqs[b.parent][:4] < 0:
            dqs[b.name] = -dqs[b.name]
    fat_tex, muscle_tex = anatomy.soft_texture
    big = np.float32(1e3)

    for z0 in range(0, nz, _SLAB):
        z1 = min(z0 + _SLAB, nz)
        shape = (z1 - z0, ny, nx)
        body_sdf = np.full(shape, big, np.float32)
        bone_sdf = np.full(shape, big, np.float32)
        bone_lab = np.zeros(shape, np.uint8)
        bone_val = np.zeros(shape, np.float32)
        bone_frac = np.zeros(shape, np.float32)
        cart_frac = np.zeros(shape, np.float32)
        blend = np.zeros((*shape, 8), np.float32)

        def sub(lo: np.ndarray, hi: np.ndarray, _z0: int = z0, _z1: int = z1):
            za, zb = max(lo[2], _z0), min(hi[2], _z1)
            if za >= zb or lo[1] >= hi[1] or lo[0] >= hi[0]:
                return None, None
            zz, yy, xx = np.meshgrid(np.arange(za, zb), np.arange(lo[1], hi[1]), np.arange(lo[0], hi[0]), indexing="ij")
            idx = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3).astype(np.float32)
            sl = (slice(za - _z0, zb - _z0), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
            return sl, idx

        for b in anatomy.bones:
            sl, idx = sub(*bone_boxes[b.name])
            if sl is None:
                continue
            sub_shape = body_sdf[sl].shape
            local = _transform32(invert_rigid(frames[b.name]) @ to_phys, idx)
            d_bone = b.shape.sdf(local).reshape(sub_shape)
            d_soft = b.soft.sdf(local).reshape(sub_shape)
            body_sdf[sl] = _smin(body_sdf[sl], d_soft, anatomy.smooth_k)
            inside = d_bone < bone_sdf[sl]
            bone_sdf[sl] = np.where(inside, d_bone, bone_sdf[sl])
            bone_lab[sl] = np.where(inside & (d_bone < 0), np.uint8(b.label), bone_lab[sl])
            frac = _frac(d_bone)
            near = (frac > 0).reshape(-1)
            if near.any():
                marrow = _INTENSITY["marrow"] * (1.0 + 0.12 * b.texture(local[near]))
                shell = _frac(d_bone.reshape(-1)[near] + _CORTEX_MM)
                val = np.zeros(frac.size, np.float32)
                val[near] = _INTENSITY["cortex"] + (marrow - _INTENSITY["cortex"]) * shell
                take = frac > bone_frac[sl]
                bone_val[sl] = np.where(take, val.reshape(sub_shape), bone_val[sl])
                bone_frac[sl] = np.maximum(bone_frac[sl], frac)
            w = np.exp(-(np.maximum(d_bone, 0.0) / anatomy.weight_sigma) ** 2)
            blend[sl] += w[..., None] * dqs[b.name].astype(np.float32)

        for j, (c, r) in centres.items():
            sl, idx = sub(*joint_boxes[j])
            if sl is None:
                continue
            rel = _transform32(to_phys, idx) - c.astype(np.float32)
            d = (np.sqrt(_dot(rel, rel)) - r).reshape(cart_frac[sl].shape)
            cart_frac[sl] = np.maximum(cart_frac[sl], _frac(d))

        inside = body_sdf < _EDGE_MM
        soft = np.zeros(shape, np.float32)
        if inside.any():
            zz, yy, xx = np.nonzero(inside)
            pts = _transform32(to_phys, np.stack([xx, yy, zz + z0], axis=1).astype(np.float32))
            rest = _dqb_apply(blend[inside], pts)
            depth = -body_sdf[inside]
            fat = _INTENSITY["fat"] * (1.0 + 0.08 * fat_tex(rest))
            muscle = _INTENSITY["muscle"] * (1.0 + 0.10 * muscle_tex(rest))
            t_skin = _smoothstep(depth, _SKIN_MM - 0.3, _SKIN_MM + 0.3)
            t_muscle = _smoothstep(depth, anatomy.muscle_depth, anatomy.muscle_depth + 1.0)
            val = _INTENSITY["skin"] + (fat - _INTENSITY["skin"]) * t_skin
            val = val + (muscle - val) * t_muscle
            soft[inside] = val * _frac(body_sdf[inside])
        out = soft + (_INTENSITY["cartilage"] - soft) * cart_frac
        out = out + (bone_val - out) * bone_frac
        image[z0:z1] = out
        labels[z0:z1] = bone_lab
        body[z0:z1] = (body_sdf < 0).astype(np.uint8)
    return image, labels, body


def _bias_field(grid: sitk.Image, rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """Smooth multiplicative field (Z, Y, X) in [1 - amplitude, 1 + amplitude], fixed in the scanner.

    A few plane waves of wavelength 1-2 field-of-view diagonals, evaluated at the voxels'
    physical points (each wave's phase is linear in the voxel index, so it is summed per axis).
    """
    nx, ny, nz = grid.GetSize()
    fov = np.linalg.norm(np.array([nx, ny, nz]) * np.asarray(grid.GetSpacing()))
    tex = _Texture.random(rng, wavelengths=(1.0 * fov, 2.0 * fov), n=6)
    to_phys = index_to_physical_matrix(grid)
    field = np.zeros((nz, ny, nx), np.float32)
    for k, phase0 in zip(tex.wavevectors, tex.phases, strict=True):
        per_index = k @ to_phys[:3, :3]  # phase change per voxel step along x, y, z
        start = float(k @ to_phys[:3, 3] + phase0)
        phase = (start + per_index[2] * np.arange(nz, dtype=np.float32)[:, None, None]
                 + per_index[1] * np.arange(ny, dtype=np.float32)[None, :, None]
                 + per_index[0] * np.arange(nx, dtype=np.float32)[None, None, :])
        field += np.cos(phase.astype(np.float32))
    lo, hi = float(field.min()), float(field.max())
    return (1.0 + amplitude * (2.0 * (field - lo) / max(hi - lo, 1e-9) - 1.0)).astype(np.float32)


def _rician(signal: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Magnitude of the signal plus complex Gaussian noise of standard deviation ``sigma``."""
    s = np.float32(sigma)
    re = signal + s * rng.standard_normal(size=signal.shape, dtype=np.float32)
    im = s * rng.standard_normal(size=signal.shape, dtype=np.float32)
    return np.sqrt(re * re + im * im)


def _to_image(array: np.ndarray, reference: sitk.Image) -> sitk.Image:
    image = sitk.GetImageFromArray(array)
    image.CopyInformation(reference)
    return image


# ============================================================================ landmarks and seeds
def _body_sdf_points(anatomy: _Anatomy, frames: dict[str, np.ndarray], points: np.ndarray) -> np.ndarray:
    """Body signed distance (N,) at physical points."""
    out = np.full(len(points), 1e3)
    for b in anatomy.bones:
        out = _smin(out, b.soft.sdf(apply_matrix(invert_rigid(frames[b.name]), points)), anatomy.smooth_k)
    return out


def _bone_sdf_points(anatomy: _Anatomy, frames: dict[str, np.ndarray], points: np.ndarray) -> np.ndarray:
    """Per-bone signed distance (B, N) at physical points."""
    return np.stack([b.shape.sdf(apply_matrix(invert_rigid(frames[b.name]), points)) for b in anatomy.bones])


def _skin_points(
    anatomy: _Anatomy, frames: dict[str, np.ndarray], starts: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """Where rays from ``starts`` (L, 3), inside the body, along ``directions`` first leave the skin."""
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    steps = np.arange(0.0, 60.0, 0.25)
    ray = starts[:, None, :] + steps[None, :, None] * u[:, None, :]
    outside = _body_sdf_points(anatomy, frames, ray.reshape(-1, 3)).reshape(len(starts), -1) > 0
    first = np.argmax(outside, axis=1)
    if not outside[np.arange(len(starts)), first].all() or np.any(first == 0):
        raise RuntimeError("phantom: a landmark ray does not start inside the body")
    lo, hi = steps[first - 1], steps[first]
    for _ in range(30):
        mid = (lo + hi) / 2
        out = _body_sdf_points(anatomy, frames, starts + mid[:, None] * u) > 0
        lo, hi = np.where(out, lo, mid), np.where(out, mid, hi)
    return starts + ((lo + hi) / 2)[:, None] * u


def _landmarks(anatomy: _Anatomy, frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Named skin points of the pose ``frames``: fingertips, knuckles, palm corners, wrist."""
    pf = frames["palm"]
    box = anatomy.bone("palm").shape.parts[0]
    rot = pf[:3, :3]
    rays: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for finger in FINGERS:
        d = anatomy.bone(f"{finger}_distal")
        rays[f"{finger}_tip"] = (apply_matrix(frames[d.name], d.shape.b), frames[d.name][:3, 1])
    for finger in FINGERS:
        rays[f"{finger}_knuckle"] = (frames[f"{finger}_proximal"][:3, 3], rot[:, 2])
    lo, hi = box.center - box.half, box.center + box.half
    for side, x, sign in (("radial", lo[0], -1.0), ("ulnar", hi[0], 1.0)):
        for end, y in (("proximal", lo[1] + 2.0), ("distal", hi[1] - 1.0)):
            rays[f"palm_{side}_{end}"] = (apply_matrix(pf, np.array([x - sign * 2.0, y, 0.0])), sign * rot[:, 0])
    rays["wrist"] = (apply_matrix(pf, np.array([box.center[0], lo[1] + 2.0, 0.0])), -rot[:, 1])
    starts = np.array([r[0] for r in rays.values()])
    directions = np.array([r[1] for r in rays.values()])
    points = _skin_points(anatomy, frames, starts, directions)
    return dict(zip(rays, points, strict=True))


def _seeds(
    anatomy: _Anatomy, frames: dict[str, np.ndarray], grid: sitk.Image, rng: np.random.Generator, *, n_background: int = 10
) -> dict[str, np.ndarray]:
    """Seed points of the pose ``frames``: along each bone's axis, and ``2 * n_background``
    background points (half in soft tissue >= 1.5 mm from every bone, half in air >= 3 mm out)."""
    out = {b.name: apply_matrix(frames[b.name], b.axis_points) for b in anatomy.bones}
    to_phys = index_to_physical_matrix(grid)
    size = np.array(grid.GetSize(), dtype=float)
    tissue, air = np.empty((0, 3)), np.empty((0, 3))
    for _ in range(50):
        cand = apply_matrix(to_phys, rng.uniform(4, size - 5, size=(4000, 3)))
        body = _body_sdf_points(anatomy, frames, cand)
        bone = _bone_sdf_points(anatomy, frames, cand).min(axis=0)
        tissue = np.concatenate([tissue, cand[(body < -0.8) & (bone > 1.5)]])[:n_background]
        air = np.concatenate([air, cand[body > 3.0]])[:n_background]
        if len(tissue) == len(air) == n_background:
            break
    else:  # pragma: no cover - the hand always has soft tissue and air around it
        raise RuntimeError("phantom: could not place the background seeds")
    out["background"] = np.concatenate([tissue, air])
    return out


# ============================================================================ entry points
def make_phantom(
    preset: str = "small",
    *,
    seed: int = 0,
    n_poses: int = 5,
    snr: float | None = 20.0,
    bias: float = 0.15,
    voxel_scale: float = 1.0,
) -> Phantom:
    """Build the synthetic MRI hand in ``n_poses`` poses with its ground truth.

    Parameters
    ----------
    preset : str
        A key of :data:`PRESETS`: ``"small"`` (96 x 96 x 64 voxels) or ``"paper"``
        (255 x 255 x 100).
    seed : int
        Seed of every random choice (anatomy jitter, grid orientation, poses, textures, noise).
        The same preset and seed give identical arrays.
    n_poses : int
        Number of scans, at least 2; ``"pose0"`` is the base pose.
    snr : float or None
        Mean noise-free soft-tissue signal of the base pose over the noise standard deviation;
        ``None`` gives noise-free images.
    bias : float
        Half range of the multiplicative bias field (0.15: +-15 %); 0 for none.
    voxel_scale : float
        Voxel edges ``voxel_scale`` times the preset's (0.78, 0.78, 1.0) mm, in [0.5, 2]: the grid
        keeps the preset's field of view, grid orientation and hand (the same anatomy and joint
        angles for the same seed, placed at the grid's centre, so the true transforms differ from
        the preset's only by the small shift of that centre) with ``round(size / voxel_scale)``
        voxels per axis: 1.25 gives about half the voxels of the preset.  Scans, true labels and
        body masks are rendered on that grid.  1 is the preset itself.

    Returns
    -------
    Phantom
    """
    if preset not in PRESETS:
        raise InputError(f"phantom preset {preset!r} is unknown; choose one of {sorted(PRESETS)}")
    if isinstance(n_poses, bool) or not isinstance(n_poses, int) or n_poses < 2:
        raise InputError(f"phantom n_poses must be an integer >= 2, got {n_poses!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"phantom seed must be a non-negative integer, got {seed!r}")
    if snr is not None and not snr > 0:
        raise InputError(f"phantom snr must be positive or None, got {snr!r}")
    if not 0 <= bias < 1:
        raise InputError(f"phantom bias must be in [0, 1), got {bias!r}")
    if isinstance(voxel_scale, bool) or not isinstance(voxel_scale, (int, float)) or not 0.5 <= voxel_scale <= 2.0:
        raise InputError(f"phantom voxel_scale must be a number in [0.5, 2], got {voxel_scale!r}")
    size = PRESETS[preset]
    spacing = tuple(float(s) * float(voxel_scale) for s in SPACING)
    grid_size = tuple(max(1, round(n / float(voxel_scale))) for n in size)

    def stream(tag: int) -> np.random.Generator:
        return np.random.default_rng([int(seed), tag])

    anatomy = _make_anatomy(size, stream(1))
    grid = _grid(grid_size, stream(2), spacing=spacing)
    pose_rng = stream(3)
    flexions = _sample_flexions(pose_rng, anatomy, n_poses)
    abductions = _sample_abductions(pose_rng, anatomy, n_poses)
    hand_frames = []
    for k in range(n_poses):
        for _ in range(200):
            frames = _forward(anatomy, flexions[k], abductions[k])
            if _min_clearance(anatomy, frames) >= _MIN_CLEARANCE_MM:
                break
            abductions[k] = {j: 0.7 * a for j, a in abductions[k].items()}
        else:  # pragma: no cover - the flexion limits keep the bones apart
            raise RuntimeError("phantom: bones collide in a sampled pose")
        hand_frames.append(frames)
    placement, motions = _place(anatomy, grid, hand_frames, stream(4))

    names = [f"pose{k}" for k in range(n_poses)]
    phys = [{b: motions[k] @ placement @ f for b, f in hand_frames[k].items()} for k in range(n_poses)]
    base = phys[0]
    transforms = {
        names[k]: {b: phys[k][b] @ invert_rigid(base[b]) for b in base} for k in range(n_poses)
    }
    transforms[names[0]] = {b: np.eye(4) for b in base}

    joints, angles = _joint_truth(anatomy, base, flexions, abductions, names)
    bias_field = _bias_field(grid, stream(5), bias) if bias > 0 else None
    images, labels, bodies = {}, {}, {}
    sigma = None
    for k, name in enumerate(names):
        centres = {
            j["name"]: (apply_matrix(transforms[name][j["parent"]], j["center"]),
                        anatomy.bone(j["parent"]).head_radius + anatomy.gap)
            for j in joints
        }
        to_base = {b: invert_rigid(t) for b, t in transforms[name].items()}
        signal, lab, body = _render_pose(anatomy, grid, phys[k], to_base, centres)
        if bias_field is not None:
            signal = signal * bias_field
        if snr is not None:
            if sigma is None:
                tissue = (body > 0) & (lab == 0)
                sigma = float(signal[tissue].mean()) / snr
            signal = _rician(signal, sigma, stream(100 + k))
        images[name] = _to_image(signal.astype(np.float32), grid)
        labels[name] = _to_image(lab, grid)
        bodies[name] = _to_image(body, grid)

    return Phantom(
        base_pose=names[0],
        images=images,
        labels=labels,
        body=bodies,
        skeleton=_skeleton(anatomy),
        transforms=transforms,
        joints=joints,
        angles=angles,
        landmarks=_landmarks(anatomy, base),
        seeds=_seeds(anatomy, base, grid, stream(6)),
    )


def _joint_truth(
    anatomy: _Anatomy,
    base: dict[str, np.ndarray],
    flexions: list[dict[str, float]],
    abductions: list[dict[str, float]],
    names: list[str],
) -> tuple[list[dict], dict[str, dict[str, dict[str, float]]]]:
    """Joint records (base-pose physical space) and per-pose angles relative to the base pose."""
    joints = []
    for b in anatomy.bones:
        if b.joint is None:
            continue
        # base-pose axes of the child: with zero base abduction, R_rel = R(f, df) @ R(a, da)
        rot = base[b.name][:3, :3]
        frame = {"flexion": rot @ np.array([-1.0, 0.0, 0.0]), "abduction": rot @ np.array([0.0, 0.0, 1.0]),
                 "twist": rot @ np.array([0.0, 1.0, 0.0])}
        ball = b.joint_kind == "mcp"
        joints.append({
            "name": b.joint,
            "parent": b.parent,
            "child": b.name,
            "center": base[b.name][:3, 3].copy(),
            "axis": None if ball else frame["flexion"],
            "kind": "ball" if ball else "hinge",
            "frame": frame,
        })
    angles = {
        name: {
            j["name"]: {
                "flexion": flexions[k][j["name"]] - flexions[0][j["name"]],
                "abduction": abductions[k].get(j["name"], 0.0) - abductions[0].get(j["name"], 0.0),
                "twist": 0.0,
            }
            for j in joints
        }
        for k, name in enumerate(names)
    }
    return joints, angles


def write_phantom(phantom: Phantom, out_dir: str | Path) -> dict[str, Path]:
    """Write the scans and ground truth of ``phantom`` under ``out_dir`` (atomically, file by file).

    Layout: ``poses/<pose>.nii.gz``, ``skeleton.yaml``, ``landmarks.mrk.json``,
    ``seeds.mrk.json``, ``truth/labels-<pose>.nii.gz``, ``truth/body-<pose>.nii.gz``,
    ``truth/transforms.json`` and ``truth/joints.json``.

    Returns
    -------
    dict
        ``"poses"`` (pose -> path), ``"skeleton"``, ``"landmarks"``, ``"seeds"``, ``"truth"``
        (the truth folder), ``"labels"`` and ``"body"`` (pose -> path), ``"transforms"``,
        ``"joints"``.
    """
    out = Path(out_dir)
    truth = out / "truth"
    poses = {p: write_image(img, out / "poses" / f"{p}.nii.gz") for p, img in phantom.images.items()}
    labels = {p: write_image(img, truth / f"labels-{p}.nii.gz") for p, img in phantom.labels.items()}
    body = {p: write_image(img, truth / f"body-{p}.nii.gz") for p, img in phantom.body.items()}
    transforms = write_json(
        {"space": SPACE, "base_pose": phantom.base_pose, "poses": phantom.transforms},
        truth / "transforms.json",
    )
    joints = write_json(
        {
            "space": SPACE,
            "base_pose": phantom.base_pose,
            "convention": _CONVENTION,
            "joints": phantom.joints,
            "angles": phantom.angles,
        },
        truth / "joints.json",
    )
    return {
        "poses": poses,
        "skeleton": write_skeleton(phantom.skeleton, out / "skeleton.yaml"),
        "landmarks": write_markups(phantom.landmarks, out / "landmarks.mrk.json"),
        "seeds": write_markups(phantom.seeds, out / "seeds.mrk.json"),
        "truth": truth,
        "labels": labels,
        "body": body,
        "transforms": transforms,
        "joints": joints,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m volpipe.phantom --preset small --seed 0 --poses 5 [--voxel-scale 1.25] OUT_DIR``."""
    parser = argparse.ArgumentParser(prog="python -m volpipe.phantom", description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="output folder")
    parser.add_argument("--preset", default="small", choices=sorted(PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--poses", type=int, default=5, help="number of poses (>= 2)")
    parser.add_argument("--voxel-scale", type=float, default=1.0,
                        help="voxel edges this many times the preset's, same field of view (0.5-2)")
    args = parser.parse_args(argv)
    try:
        phantom = make_phantom(args.preset, seed=args.seed, n_poses=args.poses, voxel_scale=args.voxel_scale)
    except InputError as exc:
        parser.error(str(exc))
    paths = write_phantom(phantom, args.out_dir)
    print(f"phantom written to {args.out_dir} ({len(paths['poses'])} poses)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
