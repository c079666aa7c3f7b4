"""The built-in generic skinned hand: a smooth closed surface with a palm and three fingers.

The skeleton matches the phantom's bones: ``palm`` (root) and ``<f>_proximal``, ``<f>_middle``,
``<f>_distal`` for f in index, middle, ring, with joints ``<f>_mcp`` (flexion + abduction),
``<f>_pip`` and ``<f>_dip`` (flexion).

Model frame (mm): fingers point along +x, the fingers are spread along y (index at +y, ring at
-y), the back of the hand faces +z (a right hand, palm down), the knuckles (MCP joints) lie near
x = 0 and the wrist at x = -50.

The surface is marching cubes of a smooth union of a rounded box (palm) and capsules (phalanges).
Example poses are joint angles sampled uniformly within the joint limits (seeded), posed by
forward kinematics and deformed by dual-quaternion skinning of smooth distance-based "true"
weights - not by linear blend skinning - so that an LBS weight fit has something to approximate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.measure import marching_cubes

from volpipe.io import InputError
from volpipe.skinning import SkinnedModel, dual_quaternion_skinning
from volpipe.spatial import rotation_matrix

__all__ = ["FINGERS", "JOINT_LIMITS_DEG", "HandGeometry", "HandPoser", "hand_geometry",
           "hand_signed_distance", "pose_hand", "builtin_hand_model"]

FINGERS = ("index", "middle", "ring")

#: (min, max) in degrees per degree of freedom; flexion bends toward the palm (-z).
JOINT_LIMITS_DEG = {
    "mcp_flexion": (-10.0, 80.0),
    "mcp_abduction": (-15.0, 15.0),
    "pip_flexion": (0.0, 95.0),
    "dip_flexion": (0.0, 70.0),
}

_FINGER_Y = {"index": 21.0, "middle": 0.0, "ring": -20.0}
_MCP_X = {"index": 0.0, "middle": 3.0, "ring": -1.0}
_LENGTHS = {"index": (40.0, 24.0, 20.0), "middle": (44.0, 28.0, 22.0), "ring": (41.0, 26.0, 21.0)}
_RADII = (8.5, 7.5, 6.5)
_PALM_CENTRE = np.array([-25.0, 0.0, 0.0])
_PALM_HALF = np.array([25.0, 31.0, 11.0])
_PALM_ROUND = 7.0
_BLEND_MM = 4.0


@dataclass(frozen=True)
class HandGeometry:
    """The rest skeleton of the hand model.

    Attributes
    ----------
    bone_names : tuple of str, length J
        Topological order, ``palm`` first.
    parents : tuple of int, length J
    joint_names : tuple of str, length J ("" for the palm)
    segments : ndarray of shape (J, 2, 3)
        Proximal and distal end of each bone's core (the palm: wrist centre and knuckle centre).
    radii : ndarray of shape (J,)
        Soft-tissue radius around each phalanx core (palm: half thickness).
    joint_centres : ndarray of shape (J, 3)
        Centre of rotation of the joint to the parent (palm: its centre).
    """

    bone_names: tuple[str, ...]
    parents: tuple[int, ...]
    joint_names: tuple[str, ...]
    segments: np.ndarray
    radii: np.ndarray
    joint_centres: np.ndarray


def hand_geometry() -> HandGeometry:
    """The rest skeleton of the built-in hand (see the module notes for the frame)."""
    names, parents, joints, segs, radii, centres = ["palm"], [-1], [""], [], [_PALM_HALF[2]], []
    segs.append([_PALM_CENTRE - [_PALM_HALF[0], 0, 0], _PALM_CENTRE + [_PALM_HALF[0], 0, 0]])
    centres.append(_PALM_CENTRE)
    for f in FINGERS:
        x = _MCP_X[f]
        parent = 0
        for (bone, joint), length, r in zip(
            (("proximal", "mcp"), ("middle", "pip"), ("distal", "dip")), _LENGTHS[f], _RADII,
            strict=True,
        ):
            start = np.array([x, _FINGER_Y[f], 0.0])
            end = start + [length, 0.0, 0.0]
            names.append(f"{f}_{bone}")
            parents.append(parent)
            joints.append(f"{f}_{joint}")
            segs.append([start, end])
            radii.append(r * (1.0 if f == "middle" else 0.95))
            centres.append(start)
            parent = len(names) - 1
            x += length
    return HandGeometry(
        bone_names=tuple(names),
        parents=tuple(parents),
        joint_names=tuple(joints),
        segments=np.asarray(segs, dtype=float),
        radii=np.asarray(radii, dtype=float),
        joint_centres=np.asarray(centres, dtype=float),
    )


def pose_hand(
    geometry: HandGeometry, angles_deg: dict[str, float | tuple[float, float]]
) -> np.ndarray:
    """Forward kinematics: bone transforms (rest point -> posed point) for joint angles.

    Parameters
    ----------
    geometry : HandGeometry
    angles_deg : dict
        ``<f>_mcp``: (flexion, abduction) or flexion; ``<f>_pip``, ``<f>_dip``: flexion.
        Missing joints stay at 0.

    Returns
    -------
    ndarray of shape (J, 4, 4)
        The palm stays fixed.
    """
    n = len(geometry.bone_names)
    out = np.tile(np.eye(4), (n, 1, 1))
    for j in range(1, n):
        value = angles_deg.get(geometry.joint_names[j], 0.0)
        flex, abd = (value if isinstance(value, tuple | list | np.ndarray) else (value, 0.0))
        rot = rotation_matrix([0, 0, 1], np.radians(abd)) @ rotation_matrix(
            [0, 1, 0], np.radians(flex)
        )
        c = geometry.joint_centres[j]
        local = np.eye(4)
        local[:3, :3] = rot
        local[:3, 3] = c - rot @ c
        out[j] = out[geometry.parents[j]] @ local
    return out


def builtin_hand_model(*, n_poses: int = 30, spacing: float = 2.5, seed: int = 0) -> SkinnedModel:
    """The built-in generic skinned hand with example poses.

    Parameters
    ----------
    n_poses : int
        Number of example poses (joint angles uniform within :data:`JOINT_LIMITS_DEG`).
    spacing : float
        Marching-cubes grid spacing in mm (2.5 mm gives about 4 700 vertices).
    seed : int
        Seed of the pose sampler.

    Returns
    -------
    SkinnedModel
        Rest surface (mm, model frame), 10 bones, true (dual-quaternion) weights, example poses
        made by dual-quaternion skinning, and the landmarks of
        :meth:`volpipe.align.HandFrame.rays` (``<f>_tip``, ``<f>_knuckle``,
        ``palm_radial_proximal`` ...) found on the surface as
        :func:`volpipe.align.propose_landmarks` finds them on a scan.
    """
    from volpipe.align import HandFrame, surface_landmarks

    geo = hand_geometry()
    verts, faces = _hand_surface(geo, spacing)
    weights = _true_weights(geo, verts)
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n_poses):
        angles: dict[str, float | tuple[float, float]] = {}
        for f in FINGERS:
            angles[f"{f}_mcp"] = (
                float(rng.uniform(*JOINT_LIMITS_DEG["mcp_flexion"])),
                float(rng.uniform(*JOINT_LIMITS_DEG["mcp_abduction"])),
            )
            angles[f"{f}_pip"] = float(rng.uniform(*JOINT_LIMITS_DEG["pip_flexion"]))
            angles[f"{f}_dip"] = float(rng.uniform(*JOINT_LIMITS_DEG["dip_flexion"]))
        poses.append(pose_hand(geo, angles))
    pose_t = np.stack(poses)
    rest_t = np.tile(np.eye(4), (len(geo.bone_names), 1, 1))
    rest_t[:, :3, 3] = geo.joint_centres
    frame = HandFrame.from_points(
        palm_centre=_PALM_CENTRE,
        mcp={f: geo.joint_centres[geo.bone_names.index(f"{f}_proximal")] for f in FINGERS},
        distal={f: geo.segments[geo.bone_names.index(f"{f}_distal")] for f in FINGERS},
        pip={f: geo.joint_centres[geo.bone_names.index(f"{f}_middle")] for f in FINGERS},
        dip={f: geo.joint_centres[geo.bone_names.index(f"{f}_distal")] for f in FINGERS},
    )
    return SkinnedModel(
        rest_vertices=verts,
        faces=faces,
        bone_names=geo.bone_names,
        parents=geo.parents,
        rest_transforms=rest_t,
        pose_transforms=pose_t,
        posed_vertices=dual_quaternion_skinning(verts, weights, pose_t),
        true_weights=weights,
        joint_names=geo.joint_names,
        landmarks=surface_landmarks(frame, verts, faces),
        source="built-in hand model",
    )


class HandPoser:
    """Pose the built-in hand so that its landmarks reach target points (model frame).

    A callable for :func:`volpipe.align.align_model`'s ``poser``: given target landmark
    positions expressed in the model frame, it fits the 12 finger joint angles (per finger MCP
    flexion and abduction, PIP and DIP flexion) by bounded least squares on the landmark
    positions, with a weak pull toward the rest pose and a soft DIP = 2/3 PIP coupling (a
    fingertip alone does not tell PIP from DIP), and returns the dual-quaternion posed surface.

    Parameters
    ----------
    model : SkinnedModel
        The built-in hand (:func:`builtin_hand_model`).
    margin_deg : float
        Widening of :data:`JOINT_LIMITS_DEG` for the fit.
    """

    def __init__(self, model: SkinnedModel, *, margin_deg: float = 15.0) -> None:
        if model.true_weights is None or not model.landmarks:
            raise InputError(f"{model.source}: HandPoser needs a model with weights and landmarks")
        self.model = model
        self.geometry = hand_geometry()
        if tuple(self.geometry.bone_names) != tuple(model.bone_names):
            raise InputError(f"{model.source}: HandPoser needs the built-in hand model's bones")
        names = list(model.landmarks)
        points = np.array([model.landmarks[n] for n in names])
        nearest = np.argmin(
            ((points[:, None, :] - model.rest_vertices[None]) ** 2).sum(axis=-1), axis=1
        )
        self._names = names
        self._points = points
        self._weights = model.true_weights[nearest]
        # landmarks that stay put (within 10 % of the model size) in all example poses: the
        # affine model -> scan map is fitted on these
        moved = np.linalg.norm(model.posed_vertices[:, nearest] - model.rest_vertices[nearest],
                               axis=-1).max(axis=0)
        self.anchors = frozenset(n for n, d in zip(names, moved, strict=True)
                                 if d <= 0.1 * model.diagonal)
        lo, hi = [], []
        for _ in FINGERS:
            for key in ("mcp_flexion", "mcp_abduction", "pip_flexion", "dip_flexion"):
                a, b = JOINT_LIMITS_DEG[key]
                lo.append(np.radians(a - margin_deg))
                hi.append(np.radians(b + margin_deg))
        self._bounds = (np.array(lo), np.array(hi))
        self.angles_deg: dict[str, float | tuple[float, float]] = {}

    def landmarks_at(self, bone_transforms: np.ndarray) -> dict[str, np.ndarray]:
        """The model's landmarks posed by ``bone_transforms`` (J, 4, 4), as the fit sees them.

        Each landmark moves by dual-quaternion skinning with the weights of its nearest vertex.
        """
        posed = dual_quaternion_skinning(self._points, self._weights, bone_transforms)
        return dict(zip(self._names, posed, strict=True))

    def _transforms(self, x: np.ndarray) -> np.ndarray:
        deg = np.degrees(x).reshape(len(FINGERS), 4)
        angles: dict[str, float | tuple[float, float]] = {}
        for f, (mf, ma, pf, dfl) in zip(FINGERS, deg, strict=True):
            angles[f"{f}_mcp"] = (float(mf), float(ma))
            angles[f"{f}_pip"] = float(pf)
            angles[f"{f}_dip"] = float(dfl)
        return pose_hand(self.geometry, angles)

    def __call__(
        self, targets: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Fit the pose to ``targets`` (name -> (3,), model frame).

        Returns
        -------
        vertices : ndarray of shape (V, 3)
            The posed model surface.
        landmarks : dict of str to ndarray of shape (3,)
            The model's landmarks in that pose.
        """
        from scipy.optimize import least_squares

        use = [i for i, n in enumerate(self._names) if n in targets]
        goal = np.array([np.asarray(targets[self._names[i]], dtype=float).reshape(3) for i in use])
        size = self.model.diagonal
        reg, couple = 0.01 * size, 0.05 * size  # mm per radian

        def residual(x: np.ndarray) -> np.ndarray:
            t = self._transforms(x)
            posed = dual_quaternion_skinning(self._points[use], self._weights[use], t)
            xr = x.reshape(len(FINGERS), 4)
            return np.concatenate([
                (posed - goal).ravel(), reg * x, couple * (xr[:, 3] - 2.0 / 3.0 * xr[:, 2]),
            ])

        x0 = np.clip(np.zeros(4 * len(FINGERS)), *self._bounds)
        fit = least_squares(residual, x0, bounds=self._bounds, x_scale=0.3)
        t = self._transforms(fit.x)
        deg = np.degrees(fit.x).reshape(len(FINGERS), 4)
        self.angles_deg = {}
        for f, (mf, ma, pf, dfl) in zip(FINGERS, deg, strict=True):
            self.angles_deg.update({f"{f}_mcp": (float(mf), float(ma)), f"{f}_pip": float(pf),
                                    f"{f}_dip": float(dfl)})
        verts = dual_quaternion_skinning(self.model.rest_vertices, self.model.true_weights, t)
        return verts, self.landmarks_at(t)


# ----------------------------------------------------------------------------- internals
def _segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distances (N, S) from points (N, 3) to segments (S, 2, 3)."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    u = np.einsum("nsc,sc->ns", points[:, None, :] - a[None], ab) / np.einsum("sc,sc->s", ab, ab)
    u = np.clip(u, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)


def _palm_sdf(points: np.ndarray) -> np.ndarray:
    q = np.abs(points - _PALM_CENTRE) - (_PALM_HALF - _PALM_ROUND)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside - _PALM_ROUND


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def hand_signed_distance(geometry: HandGeometry, points: np.ndarray) -> np.ndarray:
    """Signed distance (approximate, smooth union) to the rest hand surface, shape (N,).

    Parameters
    ----------
    geometry : HandGeometry
    points : ndarray of shape (N, 3)
        Model frame, mm.  Negative inside.
    """
    points = np.asarray(points, dtype=float)
    geo = geometry
    d = _palm_sdf(points)
    caps = _segment_distance(points, geo.segments[1:]) - geo.radii[1:][None]
    for s in range(caps.shape[1]):
        d = _smooth_min(d, caps[:, s], _BLEND_MM)
    return d


def _hand_surface(geo: HandGeometry, spacing: float, *, relax: int = 4) -> tuple[np.ndarray, np.ndarray]:
    # the grid is offset by irrational-looking fractions of a cell so that no grid point lies
    # exactly on the (axis-aligned, symmetric) surface: that gives marching cubes zero-length edges
    lo = np.minimum(geo.segments.reshape(-1, 3).min(axis=0), _PALM_CENTRE - _PALM_HALF) - 15.0
    lo = lo + spacing * np.array([0.1372, 0.2913, 0.4137])
    hi = np.maximum(geo.segments.reshape(-1, 3).max(axis=0), _PALM_CENTRE + _PALM_HALF) + 15.0
    axes = [np.arange(lo[i], hi[i] + spacing, spacing) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    sdf = hand_signed_distance(geo, grid.reshape(-1, 3)).reshape(grid.shape[:3])
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(spacing,) * 3)
    verts = verts + lo
    faces = faces.astype(np.int64)
    # relax the marching-cubes slivers: umbrella steps, each followed by a Newton step back
    # onto the zero level set of the signed distance
    from volpipe.align import umbrella_operator

    smooth = umbrella_operator(faces, len(verts))
    h = 1e-3 * spacing
    for _ in range(relax):
        verts = verts + 0.5 * (smooth @ verts - verts)
        for _ in range(2):
            d = hand_signed_distance(geo, verts)
            grad = np.stack([(hand_signed_distance(geo, verts + h * e) - d) / h for e in np.eye(3)], axis=1)
            verts = verts - (d / np.maximum((grad**2).sum(axis=1), 1e-12))[:, None] * grad
    # outward orientation: positive signed volume
    tri = verts[faces]
    volume = np.einsum("fc,fc->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def _true_weights(geo: HandGeometry, verts: np.ndarray, *, power: float = 8.0) -> np.ndarray:
    """Smooth weights: inverse distance to each bone's core to a power, top 4, normalised."""
    d = _segment_distance(verts, geo.segments)
    d[:, 0] = np.maximum(_palm_sdf(verts) + _PALM_HALF[2], 0.0)  # distance to the palm's core
    w = 1.0 / (d + 2.0) ** power
    keep = np.argsort(-w, axis=1)[:, :4]
    sparse = np.zeros_like(w)
    np.put_along_axis(sparse, keep, np.take_along_axis(w, keep, axis=1), axis=1)
    sparse[sparse < 1e-4 * sparse.max(axis=1, keepdims=True)] = 0.0
    return sparse / sparse.sum(axis=1, keepdims=True)
