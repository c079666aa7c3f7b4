"""Aligning a generic skinned surface model to a subject's scan.

1. A thin-plate-spline RBF (``scipy.interpolate.RBFInterpolator``, ``kernel="thin_plate_spline"``,
   with an affine part) maps the model's landmarks onto the scan's landmarks, matched by name;
   it warps every model vertex.
2. The warped vertices are projected onto the scan's skin: the iso-surface of the body mask
   (marching cubes in physical LPS mm, :func:`skin_surface`), nearest surface point by a
   ``cKDTree`` on triangle centroids and an exact point-triangle distance, alternating with a
   few umbrella smoothing steps so that the mesh stays regular.

Landmarks (:func:`propose_landmarks`, :func:`surface_landmarks`) are found the same way on the
model and on a scan: from the bone geometry (knuckle = MCP joint centre, fingertip = distal end of
the distal phalanx, palm centre and axes), rays are cast to the skin.  The back-of-hand direction
is ``cross(finger direction, last finger -> first finger)``: on a right hand with fingers listed
index, middle, ring it points dorsally; on a left hand palmarly, which keeps the landmark sets
consistent (the TPS then includes the mirroring) so that the warp never folds.

Names (those of ``volpipe.phantom``'s skin landmarks, and more): ``<f>_tip``, ``<f>_knuckle``,
``palm_radial_proximal``, ``palm_radial_distal``, ``palm_ulnar_proximal``, ``palm_ulnar_distal``
(radial: the side of the first finger in anatomical order), ``wrist``, ``palm_dorsal``,
``palm_palmar``, and where PIP / DIP centres are known ``<f>_pip_dorsal``, ``<f>_dip_dorsal``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import SimpleITK as sitk
from numba import njit
from scipy import ndimage
from scipy.interpolate import RBFInterpolator
from scipy.sparse import coo_matrix, diags
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from volpipe.bones import bone_ends
from volpipe.io import InputError, read_markups
from volpipe.spatial import index_to_physical_matrix

if TYPE_CHECKING:
    from volpipe.skinning import SkinnedModel

__all__ = [
    "AlignResult",
    "HandFrame",
    "align_model",
    "model_surface_weights",
    "match_landmarks",
    "skin_surface",
    "surface_distances",
    "surface_landmarks",
    "propose_landmarks",
    "scan_landmarks",
    "umbrella_operator",
    "FINGER_ORDER",
]

#: Anatomical order used to sort finger names (unknown names follow, in given order).
FINGER_ORDER = ("thumb", "index", "middle", "ring", "little", "pinky")


# ============================================================================ results
@dataclass(frozen=True)
class AlignResult:
    """The model surface aligned to a scan.

    Attributes
    ----------
    vertices : ndarray of shape (V, 3)
        Aligned vertices, LPS mm.
    faces : ndarray of shape (F, 3)
        The model's faces, reversed where the landmark map mirrors (so that they face out).
    mean_distance_mm, max_distance_mm : float
        Distance from the aligned vertices to the scan's skin surface.
    mean_distance_voxels, max_distance_voxels : float
        The same offsets measured in voxel index units of the body mask.
    tps_mean_distance_mm : float
        Mean distance of the TPS-warped vertices (before projection) to the skin.
    landmark_names : tuple of str
        Landmarks used (present in both sets).
    landmark_residual_mm : float
        Largest distance between a warped model landmark and its scan landmark.
    flipped_fraction : float
        Fraction of the aligned triangles facing against the skin at their closest skin
        point (0 for a regular, fold-free result; the model must be oriented outward).
    """

    vertices: np.ndarray
    faces: np.ndarray
    mean_distance_mm: float
    max_distance_mm: float
    mean_distance_voxels: float
    max_distance_voxels: float
    tps_mean_distance_mm: float
    landmark_names: tuple[str, ...]
    landmark_residual_mm: float
    flipped_fraction: float = 0.0

    def summary(self) -> dict[str, Any]:
        """The scalar figures, for a QC JSON."""
        return {
            "mean_distance_mm": self.mean_distance_mm,
            "max_distance_mm": self.max_distance_mm,
            "mean_distance_voxels": self.mean_distance_voxels,
            "max_distance_voxels": self.max_distance_voxels,
            "tps_mean_distance_mm": self.tps_mean_distance_mm,
            "landmark_names": list(self.landmark_names),
            "landmark_residual_mm": self.landmark_residual_mm,
            "flipped_fraction": self.flipped_fraction,
            "n_vertices": int(len(self.vertices)),
        }


# ============================================================================ landmarks
@dataclass(frozen=True)
class HandFrame:
    """Where landmark rays start and go, from a hand's bone geometry.

    Attributes
    ----------
    fingers : tuple of str
        Finger names in anatomical order.
    palm_centre : ndarray of shape (3,)
    finger_axis, width_axis, normal : ndarray of shape (3,)
        Unit vectors: palm centre -> knuckles; last -> first finger (orthogonalised);
        ``cross(finger_axis, width_axis)`` (the back of a right hand).
    mcp : dict of str to ndarray of shape (3,)
        MCP joint centre per finger.
    tip_origin, tip_direction : dict of str to ndarray of shape (3,)
        Distal end of the distal phalanx and its unit direction, per finger.
    pip, dip : dict of str to ndarray of shape (3,)
        PIP and DIP joint centres per finger, where known (they add ``<f>_pip_dorsal`` and
        ``<f>_dip_dorsal`` landmarks, cast along the finger's local back direction).
    """

    fingers: tuple[str, ...]
    palm_centre: np.ndarray
    finger_axis: np.ndarray
    width_axis: np.ndarray
    normal: np.ndarray
    mcp: dict[str, np.ndarray] = field(default_factory=dict)
    tip_origin: dict[str, np.ndarray] = field(default_factory=dict)
    tip_direction: dict[str, np.ndarray] = field(default_factory=dict)
    pip: dict[str, np.ndarray] = field(default_factory=dict)
    dip: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def from_points(
        cls,
        *,
        palm_centre: np.ndarray,
        mcp: Mapping[str, np.ndarray],
        distal: Mapping[str, np.ndarray],
        pip: Mapping[str, np.ndarray] | None = None,
        dip: Mapping[str, np.ndarray] | None = None,
    ) -> HandFrame:
        """Build the frame from the palm centre, MCP centres and distal phalanx ends.

        Parameters
        ----------
        palm_centre : array of shape (3,)
        mcp : mapping of finger name to array of shape (3,)
        distal : mapping of finger name to array of shape (2, 3)
            The two ends of the distal phalanx (either order: the one farther from the MCP
            joint is the tip end).
        pip, dip : mapping of finger name to array of shape (3,), optional
            PIP / DIP joint centres (a finger missing from either gets no such landmarks).
        """
        fingers = _sort_fingers(list(mcp))
        if len(fingers) < 2:
            raise InputError(f"hand landmarks need at least two fingers, got {fingers}")
        centre = np.asarray(palm_centre, dtype=float)
        knuckles = np.array([mcp[f] for f in fingers], dtype=float)
        fa = _unit(knuckles.mean(axis=0) - centre)
        wa = knuckles[0] - knuckles[-1]
        wa = _unit(wa - fa * np.dot(wa, fa))
        origin, direction = {}, {}
        for f in fingers:
            ends = np.asarray(distal[f], dtype=float).reshape(2, 3)
            far = np.argmax(np.linalg.norm(ends - np.asarray(mcp[f], dtype=float), axis=1))
            origin[f] = ends[far]
            direction[f] = _unit(ends[far] - ends[1 - far])
        return cls(
            fingers=tuple(fingers),
            palm_centre=centre,
            finger_axis=fa,
            width_axis=wa,
            normal=_unit(np.cross(fa, wa)),
            mcp={f: np.asarray(mcp[f], dtype=float) for f in fingers},
            tip_origin=origin,
            tip_direction=direction,
            pip={f: np.asarray(pip[f], dtype=float) for f in fingers if pip and dip
                 and f in pip and f in dip},
            dip={f: np.asarray(dip[f], dtype=float) for f in fingers if pip and dip
                 and f in pip and f in dip},
        )

    def rays(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Landmark name -> (origin, unit direction) of the ray cast to the skin.

        The palm's side rays start on the palm axis at ``-0.8`` (proximal) and ``+0.4``
        (distal) of the palm-centre-to-knuckles distance, and go across the palm: toward the
        first finger ("radial" for index-middle-ring) and toward the last ("ulnar").
        """
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for f in self.fingers:
            out[f"{f}_tip"] = (self.tip_origin[f], self.tip_direction[f])
        for f in self.fingers:
            out[f"{f}_knuckle"] = (self.mcp[f], self.normal)
        for f in self.pip:
            # back of the finger at a joint: across the local finger axis and the hand's width
            chain = (self.mcp[f], self.pip[f], self.dip[f], self.tip_origin[f])
            for k, name in ((1, "pip"), (2, "dip")):
                axis = _unit(chain[k + 1] - chain[k - 1])
                out[f"{f}_{name}_dorsal"] = (chain[k], _unit(np.cross(axis, self.width_axis)))
        c = self.palm_centre
        length = float(np.mean([np.dot(m - c, self.finger_axis) for m in self.mcp.values()]))
        for side, sign in (("radial", 1.0), ("ulnar", -1.0)):
            for end, at in (("proximal", -0.8), ("distal", 0.4)):
                out[f"palm_{side}_{end}"] = (c + at * length * self.finger_axis, sign * self.width_axis)
        out["wrist"] = (c, -self.finger_axis)
        out["palm_dorsal"] = (c, self.normal)
        out["palm_palmar"] = (c, -self.normal)
        return out


def surface_landmarks(
    frame: HandFrame, vertices: np.ndarray, faces: np.ndarray
) -> dict[str, np.ndarray]:
    """Landmarks where the frame's rays first leave a closed triangle surface.

    Parameters
    ----------
    frame : HandFrame
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)

    Returns
    -------
    dict of str to ndarray of shape (3,)
        A ray that misses the surface (an origin outside it, say) takes the surface vertex
        nearest to its origin within 30 degrees of its direction.
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    return {name: _ray_hit(v, f, o, d) for name, (o, d) in frame.rays().items()}


def propose_landmarks(
    summaries: Mapping[str, Mapping[str, Any]],
    joints: Mapping[str, Any],
    body_mask: sitk.Image,
) -> dict[str, np.ndarray]:
    """Automatic skin landmarks of a scanned hand from its bones, for subjects without a file.

    Parameters
    ----------
    summaries : mapping
        ``volpipe.bones.bone_summaries`` output: per bone ``"obb"`` (with a centre) and
        ``"ends"`` (the two ends of the bone along its long axis), LPS mm.  Needs ``palm`` (or
        the root bone named in ``joints``) and ``<f>_proximal`` / ``<f>_distal`` per finger.
    joints : mapping
        Joint centres (``volpipe.joints.fit_joints`` output, or ``{"joints": ...}`` of it):
        ``<f>_mcp`` -> a mapping with ``"center"`` (or ``"centre"``), or a point.  Where an MCP
        centre is missing the proximal phalanx's end nearest the palm is used; ``<f>_pip`` and
        ``<f>_dip`` centres, where both are given, add the ``<f>_pip_dorsal`` and
        ``<f>_dip_dorsal`` landmarks.
    body_mask : SimpleITK.Image
        Body (skin) mask of the same pose.

    Returns
    -------
    dict of str to ndarray of shape (3,)
        The landmarks of :meth:`HandFrame.rays`, on the skin, LPS mm.
    """
    frame = _frame_from_summaries(summaries, joints)
    verts, faces = skin_surface(body_mask)
    return surface_landmarks(frame, verts, faces)


def scan_landmarks(
    body_mask: sitk.Image,
    *,
    landmarks_file: str | os.PathLike[str] | None = None,
    summaries: Mapping[str, Mapping[str, Any]] | None = None,
    joints: Mapping[str, Any] | None = None,
    fill: bool = True,
) -> dict[str, np.ndarray]:
    """A subject's skin landmarks: the user's markups file takes precedence over proposals.

    Parameters
    ----------
    body_mask : SimpleITK.Image
    landmarks_file : path-like, optional
        3D Slicer markups of the subject (LPS or RAS); its points win name by name.
    summaries, joints : mapping, optional
        Bone summaries and joint centres for :func:`propose_landmarks`.
    fill : bool
        With both a file and bone geometry, add proposed landmarks for the names the file
        lacks (False: the file alone).

    Returns
    -------
    dict of str to ndarray of shape (3,) or (N, 3)

    Raises
    ------
    InputError
        If there is neither a file nor bone geometry to propose from.
    """
    user = read_markups(landmarks_file, what="subject landmarks") if landmarks_file else None
    if user is not None and (not fill or summaries is None):
        return user
    if summaries is None:
        raise InputError(
            "scan landmarks: give a landmarks file or bone summaries to propose them from"
        )
    proposed = propose_landmarks(summaries, joints or {}, body_mask)
    return {**proposed, **(user or {})}


def match_landmarks(
    model_landmarks: Mapping[str, np.ndarray] | str | os.PathLike[str],
    scan_landmarks: Mapping[str, np.ndarray] | str | os.PathLike[str],
    *,
    minimum: int = 4,
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Pair two landmark sets (mappings or Slicer markups files) by name.

    Returns
    -------
    names : tuple of str
    model_points, scan_points : ndarray of shape (N, 3)
        A label with several points is represented by their mean.

    Raises
    ------
    InputError
        If fewer than ``minimum`` names match (the message names both sources).
    """
    model, model_src = _landmark_dict(model_landmarks, "model landmarks")
    scan, scan_src = _landmark_dict(scan_landmarks, "scan landmarks")
    names = tuple(n for n in model if n in scan)
    if len(names) < minimum:
        raise InputError(
            f"only {len(names)} landmark names match between {model_src} ({sorted(model)}) and "
            f"{scan_src} ({sorted(scan)}); the alignment needs at least {minimum}"
        )
    mp = np.array([np.atleast_2d(model[n]).mean(axis=0) for n in names])
    sp = np.array([np.atleast_2d(scan[n]).mean(axis=0) for n in names])
    return names, mp, sp


# ============================================================================ the skin
def skin_surface(
    body_mask: sitk.Image, *, smoothing_voxels: float = 0.7, largest_component: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The skin iso-surface of a body mask, in physical LPS mm.

    Parameters
    ----------
    body_mask : SimpleITK.Image
        Non-zero inside the body.
    smoothing_voxels : float
        Gaussian sigma (in voxels) applied to the mask before marching cubes at 0.5
        (sub-voxel smooth surface; 0: the raw staircase).
    largest_component : bool
        Keep only the largest 26-connected part of the mask (stray blobs are not skin).

    Returns
    -------
    vertices : ndarray of shape (N, 3)
    faces : ndarray of shape (M, 3)
        Closed (the mask is padded), oriented outward.
    """
    mask = sitk.GetArrayFromImage(body_mask) > 0  # [z, y, x]
    if not mask.any():
        raise InputError("body mask is empty: there is no skin surface to align to")
    if largest_component:
        parts, n = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
        if n > 1:
            mask = parts == 1 + int(np.argmax(np.bincount(parts.ravel())[1:]))
    field_ = np.pad(mask.astype(np.float32), 2)
    if smoothing_voxels > 0:
        field_ = ndimage.gaussian_filter(field_, smoothing_voxels)
    verts_zyx, faces, _, _ = marching_cubes(field_, level=0.5)
    idx_xyz = verts_zyx[:, ::-1] - 2.0
    m = index_to_physical_matrix(body_mask)
    verts = idx_xyz @ m[:3, :3].T + m[:3, 3]
    faces = faces.astype(np.int64)
    tri = verts[faces]
    volume = np.einsum("fc,fc->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    if volume < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


class _Surface:
    """Closest points on a triangle mesh (candidates from a centroid k-d tree)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, candidates: int = 8) -> None:
        self.tri = np.ascontiguousarray(vertices[faces], dtype=float)  # (M, 3, 3)
        self.tree = cKDTree(self.tri.mean(axis=1))
        self.k = min(candidates, len(faces))

    def closest(self, points: np.ndarray) -> np.ndarray:
        """Closest surface points (N, 3) to ``points`` (N, 3)."""
        return self.closest_with_face(points)[0]

    def closest_with_face(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points (N, 3) and the index (N,) of the triangle they lie on."""
        pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        _, cand = self.tree.query(pts, k=self.k)
        cand = np.ascontiguousarray(cand.reshape(len(pts), -1), dtype=np.int64)
        out = np.empty_like(pts)
        face = np.empty(len(pts), dtype=np.int64)
        _closest_kernel(pts, self.tri, cand, out, face)
        return out, face

    def along_lines(
        self, points: np.ndarray, directions: np.ndarray, max_distance: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest surface crossing of the line through each point along its direction.

        Parameters
        ----------
        points, directions : ndarray of shape (N, 3)
        max_distance : float
            Crossings farther than this (either way along the line) are ignored.

        Returns
        -------
        crossing : ndarray of shape (N, 3)
            The crossing point (the point itself where none was found).
        found : ndarray of shape (N,), bool
        """
        pts = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        dirs = np.ascontiguousarray(directions, dtype=float).reshape(-1, 3)
        edge = float(np.linalg.norm(self.tri - self.tri.mean(axis=1, keepdims=True), axis=2).max())
        _, cand = self.tree.query(pts, k=min(64, len(self.tri)), distance_upper_bound=max_distance + edge)
        cand = np.ascontiguousarray(cand.reshape(len(pts), -1), dtype=np.int64)  # len(tri): none
        out = pts.copy()
        found = np.zeros(len(pts), dtype=np.bool_)
        _line_kernel(pts, dirs, self.tri, cand, float(max_distance), out, found)
        return out, found

    def face_normals(self, faces: np.ndarray) -> np.ndarray:
        """Unit normals (N, 3) of triangles ``faces`` (N,)."""
        t = self.tri[faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def surface_distances(
    points: np.ndarray, body_mask: sitk.Image, *, surface: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Distances of points to the skin surface of a body mask, in mm and in voxels.

    Parameters
    ----------
    points : ndarray of shape (N, 3)
        LPS mm.
    body_mask : SimpleITK.Image
    surface : (vertices, faces), optional
        A precomputed :func:`skin_surface`.

    Returns
    -------
    mm, voxels : ndarray of shape (N,)
        Euclidean distance, and the length of the same offset in continuous voxel indices.
    """
    verts, faces = surface if surface is not None else skin_surface(body_mask)
    pts = np.asarray(points, dtype=float)
    offset = _Surface(verts, faces).closest(pts) - pts
    to_index = np.linalg.inv(index_to_physical_matrix(body_mask)[:3, :3])
    return np.linalg.norm(offset, axis=1), np.linalg.norm(offset @ to_index.T, axis=1)


# ============================================================================ alignment
def align_model(
    model_vertices: np.ndarray,
    model_faces: np.ndarray,
    model_landmarks: Mapping[str, np.ndarray] | str | os.PathLike[str],
    scan_landmarks: Mapping[str, np.ndarray] | str | os.PathLike[str],
    body_mask: sitk.Image,
    *,
    tps_smoothing: float = 1.0,
    iterations: int = 5,
    relaxation: float = 0.5,
    project: bool = True,
    poser: Callable[[dict[str, np.ndarray]], tuple[np.ndarray, dict[str, np.ndarray]]]
    | None = None,
    pose_rounds: int = 3,
    affine_rounds: int = 10,
    fit_rounds: int = 10,
    coverage_reach_mm: float | None = None,
    projection: str = "nearest",
    normal_max_mm: float | None = None,
) -> AlignResult:
    """Warp a model surface onto a scan's skin: landmark TPS, then projection to the skin.

    Parameters
    ----------
    model_vertices : ndarray of shape (V, 3)
        Model frame (mm).
    model_faces : ndarray of shape (F, 3)
    model_landmarks, scan_landmarks : mapping of name to point (3,), or markups file path
        Matched by name; at least 4 names must match (and not all lie in one plane).
    body_mask : SimpleITK.Image
        The scan's body mask (non-zero inside); its geometry defines LPS mm and voxels.
    tps_smoothing : float
        ``RBFInterpolator`` smoothing, with both landmark sets scaled to unit RMS spread (so
        that it does not depend on the size of the hand); 0: the warp passes through the
        landmarks; larger values tend to the affine fit (imprecise landmarks).
    iterations : int
        Smoothing + re-projection rounds after the first projection.
    relaxation : float
        Umbrella-operator step of each smoothing round (0 < relaxation <= 1).
    project : bool
        Whether to project onto the skin at all (False: the TPS warp alone).
    poser : callable, optional
        Articulates the model before the TPS (e.g. ``volpipe.handmodel.HandPoser(model)``):
        called with the scan landmarks mapped into the model frame (by the least-squares affine
        map from the current model landmarks: those in ``poser.anchors``, landmarks that barely
        move with the joints, where it has at least 4 of the matched ones spanning 3-D), it
        returns the posed model vertices (same vertex order) and landmarks.  Without it, a bent
        scan pose must be absorbed by the TPS alone.
    pose_rounds : int
        Affine fit + pose fit rounds when ``poser`` is given.
    affine_rounds : int
        Rounds of symmetric closest-point affine refinement of the warped mesh (corrects a
        warp skewed by imprecise landmarks; 0: none).
    fit_rounds : int
        Rounds of symmetric closest-point fitting before the projection: each vertex moves
        toward its closest skin point and toward the skin points whose closest vertex it is
        (so that skin the warp left uncovered pulls the mesh), the displacements smoothed
        over the mesh (0: plain projection).
    coverage_reach_mm : float, optional
        Skin points farther than this from the TPS-warped mesh do not pull it (in the affine
        and the symmetric fits): skin the model does not have, such as a forearm beyond its
        wrist.  Default: 3 x the 90th percentile of the warped vertices' distances to the
        skin, and at least 2 voxels.
    projection : {"nearest", "normal"}
        How vertices go onto the skin after that: to the nearest skin point, or along the
        mesh's vertex normal (the nearest crossing either way within ``normal_max_mm``;
        vertices without one go to the nearest point).
    normal_max_mm : float, optional
        Reach of the normal projection (default: 3 voxels of the coarsest spacing).

    Returns
    -------
    AlignResult

    Raises
    ------
    InputError
        Too few matching landmarks, degenerate (coplanar) landmarks, bad shapes, empty mask.
    """
    v = np.asarray(model_vertices, dtype=float)
    f = np.asarray(model_faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"align_model: model vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
        raise InputError("align_model: model faces must be (F, 3) indices into the vertices")
    if projection not in ("nearest", "normal"):
        raise InputError(f"align_model: projection must be 'nearest' or 'normal', not {projection!r}")
    n_vertices = len(v)
    names, mp, sp = match_landmarks(model_landmarks, scan_landmarks)
    _check_spread(names, mp)
    if poser is not None:
        anchors = [i for i, n in enumerate(names) if n in getattr(poser, "anchors", ())]
        try:
            _check_spread([names[i] for i in anchors], mp[anchors])
        except InputError:
            anchors = []
        use = anchors if len(anchors) >= 4 else list(range(len(names)))
        for _ in range(max(1, pose_rounds)):
            affine = _affine_fit(mp[use], sp[use])
            targets = (sp - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
            v, posed_lm = poser(dict(zip(names, targets, strict=True)))
            v = np.asarray(v, dtype=float)
            if v.shape != (n_vertices, 3):
                raise InputError(
                    f"align_model: the poser returned vertices of shape {v.shape}, not "
                    f"({n_vertices}, 3): it must pose the model whose vertices were given"
                )
            mp = np.array([posed_lm[n] for n in names], dtype=float)
            _check_spread(names, mp)
    warp = _tps(mp, sp, tps_smoothing)
    warped = warp(v)
    if np.linalg.det(_affine_fit(mp, sp)[:3, :3]) < 0:
        f = f[:, ::-1].copy()  # a mirroring warp (a left scan of a right model): keep outward
    residual = float(np.linalg.norm(warp(mp) - sp, axis=1).max())
    surf_v, surf_f = skin_surface(body_mask)
    surface = _Surface(surf_v, surf_f)
    tps_mean = float(np.linalg.norm(surface.closest(warped) - warped, axis=1).mean())
    out = warped
    reach = normal_max_mm if normal_max_mm is not None else 3.0 * max(body_mask.GetSpacing())

    def to_skin(points: np.ndarray) -> np.ndarray:
        if projection == "nearest":
            return surface.closest(points)
        hit, found = surface.along_lines(points, _vertex_normals(points, f), reach)
        if not found.all():
            hit[~found] = surface.closest(points[~found])
        return hit

    if project:
        smooth = umbrella_operator(f, len(v))
        # skin the model can cover: near the TPS-warped mesh (a forearm beyond the model's
        # wrist, say, must not pull it)
        if coverage_reach_mm is None:
            fwd = np.linalg.norm(surface.closest(warped) - warped, axis=1)
            coverage_reach_mm = max(3.0 * float(np.percentile(fwd, 90)),
                                    2.0 * max(body_mask.GetSpacing()))
        near = cKDTree(warped).query(surf_v, distance_upper_bound=coverage_reach_mm)[0]
        cover = surf_v[np.isfinite(near)]
        out = _affine_icp(out, cover, surface, rounds=affine_rounds)
        out = _fit_to_surface(out, cover, surface, smooth, rounds=fit_rounds)
        out = to_skin(out)
        for _ in range(iterations):
            out = out + relaxation * (smooth @ out - out)
            out = to_skin(out)
    mm, vox = surface_distances(out, body_mask, surface=(surf_v, surf_f))
    tri = out[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    _, skin_face = surface.closest_with_face(tri.mean(axis=1))
    flipped = float(np.mean(np.einsum("fc,fc->f", normals, surface.face_normals(skin_face)) <= 0))
    return AlignResult(
        vertices=out,
        faces=f.copy(),
        mean_distance_mm=float(mm.mean()),
        max_distance_mm=float(mm.max()),
        mean_distance_voxels=float(vox.mean()),
        max_distance_voxels=float(vox.max()),
        tps_mean_distance_mm=tps_mean,
        landmark_names=names,
        landmark_residual_mm=residual,
        flipped_fraction=flipped,
    )


def model_surface_weights(
    model: SkinnedModel,
    scan_landmarks: Mapping[str, np.ndarray] | str | os.PathLike[str],
    body_mask: sitk.Image,
    bone_names: Sequence[str],
    *,
    max_influences: int = 4,
    **options: Any,
) -> tuple[np.ndarray, np.ndarray, AlignResult]:
    """Surface points and weights for per-voxel weights: fit, align, reorder, in one call.

    Fits the model's LBS weights from its example poses (:func:`volpipe.skinning.fit_weights`),
    aligns its rest surface to the scan (:func:`align_model` with the model's own landmarks)
    and puts the weight columns in ``bone_names`` order.

    Parameters
    ----------
    model : SkinnedModel
        E.g. ``volpipe.handmodel.builtin_hand_model()``.
    scan_landmarks : mapping or markups path
        The subject's skin landmarks (see :func:`scan_landmarks`).
    body_mask : SimpleITK.Image
    bone_names : sequence of str
        The subject skeleton's bones (``Skeleton.names``); all must be bones of the model.
    max_influences : int
        Influence limit of the fit.
    **options
        Keyword options of :func:`align_model`.

    Returns
    -------
    points : ndarray of shape (V, 3)
        Aligned vertices, LPS mm.
    weights : ndarray of shape (V, len(bone_names))
    result : AlignResult
    """
    from volpipe.skinning import fit_weights, reorder_weights

    reorder_weights(np.eye(model.n_bones), model.bone_names, bone_names, source=model.source)
    weights = fit_weights(model.rest_vertices, model.posed_vertices, model.pose_transforms,
                          max_influences=max_influences)
    result = align_model(model.rest_vertices, model.faces, model.landmarks, scan_landmarks,
                         body_mask, **options)
    return result.vertices, reorder_weights(weights, model.bone_names, bone_names,
                                            source=model.source), result


# ============================================================================ internals
def _check_spread(names: Sequence[str], points: np.ndarray) -> None:
    centred = points - points.mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[-1] < 1e-3 * max(1.0, np.abs(centred).max()):
        raise InputError(
            f"align_model: the {len(names)} matched landmarks {list(names)} lie in one plane or "
            "line; the thin-plate spline needs landmarks that span 3-D"
        )


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) (not normalised; zero for unused vertices)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    return out


def _tps(src: np.ndarray, dst: np.ndarray, smoothing: float) -> Callable[[np.ndarray], np.ndarray]:
    """Thin-plate-spline map ``src`` -> ``dst`` (N, 3), fitted in unit-spread coordinates."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    ss = float(np.sqrt(((src - cs) ** 2).sum(axis=1).mean())) or 1.0
    sd = float(np.sqrt(((dst - cd) ** 2).sum(axis=1).mean())) or 1.0
    rbf = RBFInterpolator((src - cs) / ss, (dst - cd) / sd, kernel="thin_plate_spline",
                          smoothing=smoothing, degree=1)

    def warp(points: np.ndarray) -> np.ndarray:
        return rbf((np.asarray(points, dtype=float) - cs) / ss) * sd + cd

    return warp


def _affine_icp(
    vertices: np.ndarray, skin_points: np.ndarray, surface: _Surface, *, rounds: int
) -> np.ndarray:
    """Symmetric closest-point ICP with a global affine map (both correspondence directions)."""
    out = vertices.copy()
    for _ in range(rounds):
        fwd = surface.closest(out)
        nearest = cKDTree(out).query(skin_points)[1]
        src = np.concatenate([out, out[nearest]])
        dst = np.concatenate([fwd, skin_points])
        m = _affine_fit(src, dst)
        out = out @ m[:3, :3].T + m[:3, 3]
    return out


def _fit_to_surface(
    vertices: np.ndarray,
    skin_points: np.ndarray,
    surface: _Surface,
    smooth: Any,
    *,
    rounds: int,
    smoothing_steps: int = 3,
) -> np.ndarray:
    """Symmetric closest-point fitting of a mesh to a surface with smoothed displacements."""
    out = vertices.copy()
    n = len(out)
    for _ in range(rounds):
        target = surface.closest(out)
        nearest = cKDTree(out).query(skin_points)[1]
        pull = np.zeros_like(out)
        np.add.at(pull, nearest, skin_points)
        count = np.bincount(nearest, minlength=n).astype(float)
        target = (target + pull) / (1.0 + count)[:, None]
        disp = target - out
        for _ in range(smoothing_steps):
            disp = 0.5 * (disp + smooth @ disp)
        out = out + disp
    return out


def _affine_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares 4x4 affine map taking ``src`` (N, 3) to ``dst`` (N, 3)."""
    h = np.hstack([src, np.ones((len(src), 1))])
    sol = np.linalg.lstsq(h, dst, rcond=None)[0]  # (4, 3)
    out = np.eye(4)
    out[:3, :] = sol.T
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if n == 0:
        raise InputError("hand landmarks: degenerate bone geometry (zero-length axis)")
    return v / n


def _sort_fingers(names: Sequence[str]) -> list[str]:
    known = [n for n in FINGER_ORDER if n in names]
    return known + [n for n in names if n not in known]


def _landmark_dict(
    value: Mapping[str, np.ndarray] | str | os.PathLike[str], what: str
) -> tuple[dict[str, np.ndarray], str]:
    if isinstance(value, str | os.PathLike):
        return read_markups(value, what=what), f"{what} file {Path(value)}"
    out = {}
    for k, p in value.items():
        arr = np.asarray(p, dtype=float)
        if arr.shape[-1:] != (3,) or not np.all(np.isfinite(arr)):
            raise InputError(f"{what}: landmark {k!r} must be a finite 3-D point, got {arr.shape}")
        out[str(k)] = arr
    return out, what


def _ray_hit(verts: np.ndarray, faces: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """First intersection (t > 0) of a ray with a triangle mesh (Moller-Trumbore)."""
    o = np.asarray(origin, dtype=float)
    d = _unit(direction)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    e1, e2 = b - a, c - a
    pv = np.cross(d, e2)
    det = np.einsum("fc,fc->f", e1, pv)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - a
    u = np.einsum("fc,fc->f", tv, pv) * inv
    qv = np.cross(tv, e1)
    w = (qv @ d) * inv
    t = np.einsum("fc,fc->f", e2, qv) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-9)
    if hit.any():
        return o + t[hit].min() * d
    rel = verts - o
    dist = np.linalg.norm(rel, axis=1)
    cone = rel @ d > np.cos(np.radians(30.0)) * dist
    pool = np.flatnonzero(cone) if cone.any() else np.arange(len(verts))
    return verts[pool[np.argmin(dist[pool])]].copy()


@njit(cache=True)
def _line_kernel(
    points: np.ndarray, dirs: np.ndarray, tri: np.ndarray, cand: np.ndarray, max_t: float,
    out: np.ndarray, found: np.ndarray,
) -> None:
    """Per point, the crossing of its line with candidate triangles nearest to it (|t| <= max_t).

    ``cand`` (N, k) holds triangle indices; ``len(tri)`` marks no candidate.
    """
    for i in range(points.shape[0]):
        ox, oy, oz = points[i, 0], points[i, 1], points[i, 2]
        n = np.sqrt(dirs[i, 0] ** 2 + dirs[i, 1] ** 2 + dirs[i, 2] ** 2)
        if n == 0.0:
            continue
        dx, dy, dz = dirs[i, 0] / n, dirs[i, 1] / n, dirs[i, 2] / n
        best = max_t
        for k in range(cand.shape[1]):
            f = cand[i, k]
            if f >= tri.shape[0]:
                break
            ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
            e1x, e1y, e1z = tri[f, 1, 0] - ax, tri[f, 1, 1] - ay, tri[f, 1, 2] - az
            e2x, e2y, e2z = tri[f, 2, 0] - ax, tri[f, 2, 1] - ay, tri[f, 2, 2] - az
            px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            if abs(det) < 1e-14:
                continue
            inv = 1.0 / det
            tx, ty, tz = ox - ax, oy - ay, oz - az
            u = (tx * px + ty * py + tz * pz) * inv
            if u < 0.0 or u > 1.0:
                continue
            qx, qy, qz = ty * e1z - tz * e1y, tz * e1x - tx * e1z, tx * e1y - ty * e1x
            v = (dx * qx + dy * qy + dz * qz) * inv
            if v < 0.0 or u + v > 1.0:
                continue
            t = (e2x * qx + e2y * qy + e2z * qz) * inv
            if abs(t) <= best:
                best = abs(t)
                out[i, 0], out[i, 1], out[i, 2] = ox + t * dx, oy + t * dy, oz + t * dz
                found[i] = True


@njit(cache=True)
def _closest_kernel(
    points: np.ndarray, tri: np.ndarray, cand: np.ndarray, out: np.ndarray, face: np.ndarray
) -> None:
    """Per point, the closest point over candidate triangles (Ericson, RTCD 5.1.5)."""
    q = np.empty(3)
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        for k in range(cand.shape[1]):
            f = cand[i, k]
            ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
            abx, aby, abz = tri[f, 1, 0] - ax, tri[f, 1, 1] - ay, tri[f, 1, 2] - az
            acx, acy, acz = tri[f, 2, 0] - ax, tri[f, 2, 1] - ay, tri[f, 2, 2] - az
            apx, apy, apz = px - ax, py - ay, pz - az
            d1 = abx * apx + aby * apy + abz * apz
            d2 = acx * apx + acy * apy + acz * apz
            bpx, bpy, bpz = apx - abx, apy - aby, apz - abz
            d3 = abx * bpx + aby * bpy + abz * bpz
            d4 = acx * bpx + acy * bpy + acz * bpz
            cpx, cpy, cpz = apx - acx, apy - acy, apz - acz
            d5 = abx * cpx + aby * cpy + abz * cpz
            d6 = acx * cpx + acy * cpy + acz * cpz
            va = d3 * d6 - d5 * d4
            vb = d5 * d2 - d1 * d6
            vc = d1 * d4 - d3 * d2
            if d1 <= 0.0 and d2 <= 0.0:
                v, w = 0.0, 0.0
            elif d3 >= 0.0 and d4 <= d3:
                v, w = 1.0, 0.0
            elif d6 >= 0.0 and d5 <= d6:
                v, w = 0.0, 1.0
            elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                v, w = d1 / max(d1 - d3, 1e-300), 0.0
            elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                v, w = 0.0, d2 / max(d2 - d6, 1e-300)
            elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                w = (d4 - d3) / max((d4 - d3) + (d5 - d6), 1e-300)
                v = 1.0 - w
            else:
                den = va + vb + vc
                den = den if abs(den) > 1e-300 else 1e-300
                v, w = vb / den, vc / den
            q[0] = ax + v * abx + w * acx
            q[1] = ay + v * aby + w * acy
            q[2] = az + v * abz + w * acz
            d = (q[0] - px) ** 2 + (q[1] - py) ** 2 + (q[2] - pz) ** 2
            if d < best:
                best = d
                out[i, 0], out[i, 1], out[i, 2] = q[0], q[1], q[2]
                face[i] = f


def umbrella_operator(faces: np.ndarray, n: int) -> Any:
    """Sparse (n, n) matrix averaging each vertex's edge neighbours (``faces`` (F, 3)).

    ``v + lam * (U @ v - v)`` is one umbrella (Laplacian) smoothing step.
    """
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adj = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    return diags(1.0 / deg) @ adj


def _point(value: Any) -> np.ndarray | None:
    if isinstance(value, Mapping):
        for key in ("center", "centre", "position", "point"):
            if key in value:
                return np.asarray(value[key], dtype=float).reshape(3)
        return None
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    return arr.reshape(3) if arr.size == 3 else None


def _obb_centre(summary: Mapping[str, Any], name: str) -> np.ndarray:
    obb = summary.get("obb")
    centre = _point(obb) if obb is not None else None
    if centre is None:
        centre = _point(summary.get("centroid"))
    if centre is None:
        raise InputError(f"bone summaries: bone {name!r} has no 'obb' centre")
    return centre


def _frame_from_summaries(summaries: Mapping[str, Mapping[str, Any]], joints: Mapping[str, Any]) -> HandFrame:
    table = joints.get("joints", joints) if isinstance(joints, Mapping) else joints
    if isinstance(table, Sequence) and not isinstance(table, str):
        table = {str(j.get("name")): j for j in table if isinstance(j, Mapping)}
    fingers = [b[: -len("_proximal")] for b in summaries if b.endswith("_proximal")]
    fingers = [f for f in fingers if f"{f}_distal" in summaries]
    if len(fingers) < 2:
        raise InputError(
            f"bone summaries: need '<finger>_proximal' and '<finger>_distal' for two or more "
            f"fingers to place landmarks; bones: {sorted(summaries)}"
        )
    palm = "palm" if "palm" in summaries else None
    if palm is None:
        raise InputError(f"bone summaries: no 'palm' bone; bones: {sorted(summaries)}")
    centre = _obb_centre(summaries[palm], palm)
    def centre_of(joint: str) -> np.ndarray | None:
        return _point(table.get(joint)) if isinstance(table, Mapping) else None

    mcp, distal, pip, dip = {}, {}, {}, {}
    for f in fingers:
        c = centre_of(f"{f}_mcp")
        if c is None:
            ends = bone_ends(summaries[f"{f}_proximal"], f"{f}_proximal")
            c = ends[np.argmin(np.linalg.norm(ends - centre, axis=1))]
        mcp[f] = c
        distal[f] = bone_ends(summaries[f"{f}_distal"], f"{f}_distal")
        p, d = centre_of(f"{f}_pip"), centre_of(f"{f}_dip")
        if p is not None and d is not None:
            pip[f], dip[f] = p, d
    return HandFrame.from_points(palm_centre=centre, mcp=mcp, distal=distal, pip=pip, dip=dip)
