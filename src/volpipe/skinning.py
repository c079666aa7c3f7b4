"""Surface skinning weights from example poses, and the skinned surface models they come from.

A skinned surface model (:class:`SkinnedModel`) holds a rest (bind-pose) triangle surface, its
bones, and example poses: per pose one 4x4 transform per bone that maps a rest point to its posed
point (volpipe's convention), and the posed vertices.  :func:`fit_weights` recovers per-vertex
linear-blend-skinning weights from such examples by non-negative least squares with a sum-to-one
constraint and at most ``max_influences`` bones per vertex; :func:`lbs` poses a surface with
weights, :func:`dual_quaternion_skinning` with dual quaternions.

Models come from

* :func:`model_from_gltf` - any rigged glTF 2.0 file (skin joints, inverse bind matrices, node
  hierarchy, ``JOINTS_n`` / ``WEIGHTS_n``); example poses are sampled from its animations
  (STEP / LINEAR / CUBICSPLINE keyframes, quaternion slerp);
* :func:`model_from_libigl` - a libigl mesh (``.obj``), weights and LBS animation (``.dmat``);
* :func:`volpipe.handmodel.builtin_hand_model` - the built-in generic hand.

Shapes: vertices ``(V, 3)``, faces ``(F, 3)``, weights ``(V, J)``, one pose's bone transforms
``(J, 4, 4)``, K poses ``(K, J, 4, 4)`` and posed vertices ``(K, V, 3)``.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

from volpipe.io import InputError

__all__ = [
    "SkinnedModel",
    "fit_weights",
    "identical_bone_groups",
    "reorder_weights",
    "lbs",
    "dual_quaternion_skinning",
    "reconstruction_errors",
    "reconstruction_rmse",
    "bounding_box_diagonal",
    "read_dmat",
    "read_obj",
    "model_from_libigl",
    "model_from_gltf",
]


# ============================================================================ the model
@dataclass(frozen=True)
class SkinnedModel:
    """A skinned triangle surface with example poses.

    Parameters
    ----------
    rest_vertices : ndarray of shape (V, 3)
        Rest (bind-pose) vertices, in the model frame (mm for the built-in hand).
    faces : ndarray of shape (F, 3)
        Triangles, vertex indices, counter-clockwise seen from outside where known.
    bone_names : tuple of str, length J
        Bone (glTF: joint node) names.
    parents : tuple of int, length J
        Index of each bone's parent bone, -1 for a root.
    rest_transforms : ndarray of shape (J, 4, 4)
        Bone frame -> model frame at rest (the inverse of glTF's inverse bind matrices).
    pose_transforms : ndarray of shape (K, J, 4, 4)
        Per example pose and bone: rest point -> posed point.
    posed_vertices : ndarray of shape (K, V, 3)
        The example poses' vertices.
    true_weights : ndarray of shape (V, J) or None
        The weights the example poses were made with, where known.
    joint_names : tuple of str, length J
        Name of the joint between each bone and its parent ("" for a root).
    landmarks : dict of str to ndarray of shape (3,)
        Named points on the rest surface (model frame).
    source : str
        Where the model came from, for messages.
    """

    rest_vertices: np.ndarray
    faces: np.ndarray
    bone_names: tuple[str, ...]
    parents: tuple[int, ...]
    rest_transforms: np.ndarray
    pose_transforms: np.ndarray
    posed_vertices: np.ndarray
    true_weights: np.ndarray | None = None
    joint_names: tuple[str, ...] = ()
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = "skinned model"

    def __post_init__(self) -> None:
        v, f = np.asarray(self.rest_vertices), np.asarray(self.faces)
        j, k = len(self.bone_names), len(self.pose_transforms)
        where = self.source
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(f"{where}: rest vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise InputError(f"{where}: faces must be (F, 3) indices into the {len(v)} vertices")
        if len(self.parents) != j or np.shape(self.rest_transforms) != (j, 4, 4):
            raise InputError(f"{where}: parents / rest transforms do not match the {j} bones")
        if np.shape(self.pose_transforms)[1:] != (j, 4, 4):
            raise InputError(f"{where}: pose transforms must have shape (K, {j}, 4, 4)")
        if np.shape(self.posed_vertices) != (k, len(v), 3):
            raise InputError(f"{where}: posed vertices must have shape ({k}, {len(v)}, 3)")
        if self.true_weights is not None and np.shape(self.true_weights) != (len(v), j):
            raise InputError(f"{where}: true weights must have shape ({len(v)}, {j})")
        if self.joint_names and len(self.joint_names) != j:
            raise InputError(f"{where}: joint names do not match the {j} bones")

    @property
    def n_vertices(self) -> int:
        """V."""
        return len(self.rest_vertices)

    @property
    def n_bones(self) -> int:
        """J."""
        return len(self.bone_names)

    @property
    def n_poses(self) -> int:
        """K."""
        return len(self.pose_transforms)

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal of the rest vertices."""
        return bounding_box_diagonal(self.rest_vertices)


# ============================================================================ skinning
def lbs(rest_vertices: np.ndarray, weights: np.ndarray, bone_transforms: np.ndarray) -> np.ndarray:
    """Linear blend skinning.

    Parameters
    ----------
    rest_vertices : ndarray of shape (V, 3)
    weights : ndarray of shape (V, J)
    bone_transforms : ndarray of shape (J, 4, 4) or (K, J, 4, 4)
        Rest point -> posed point, per bone (and pose).

    Returns
    -------
    ndarray of shape (V, 3) or (K, V, 3)
        ``sum_j w_vj T_j [v, 1]``.
    """
    v = np.asarray(rest_vertices, dtype=float)
    w = np.asarray(weights, dtype=float)
    t = np.asarray(bone_transforms, dtype=float)
    single = t.ndim == 3
    t = t[None] if single else t
    if v.ndim != 2 or v.shape[1] != 3 or w.shape != (len(v), t.shape[1]) or t.shape[2:] != (4, 4):
        raise InputError(
            f"lbs: shapes do not fit: vertices {v.shape}, weights {w.shape}, "
            f"transforms {np.shape(bone_transforms)}"
        )
    n_k, n_j = t.shape[:2]
    # blended matrices (K, V, 3, 4) by one BLAS product, then applied per vertex
    blended = (w @ t[:, :, :3, :].transpose(1, 0, 2, 3).reshape(n_j, -1)).reshape(
        len(v), n_k, 3, 4
    ).transpose(1, 0, 2, 3)
    out = (blended[..., :3] * v[None, :, None, :]).sum(axis=-1) + blended[..., 3]
    return out[0] if single else out


def dual_quaternion_skinning(
    rest_vertices: np.ndarray, weights: np.ndarray, bone_transforms: np.ndarray
) -> np.ndarray:
    """Dual-quaternion skinning (Kavan et al. 2008) with rigid bone transforms.

    Parameters
    ----------
    rest_vertices : ndarray of shape (V, 3)
    weights : ndarray of shape (V, J)
    bone_transforms : ndarray of shape (J, 4, 4) or (K, J, 4, 4)
        Rigid rest -> pose transforms (any scale or shear is ignored).

    Returns
    -------
    ndarray of shape (V, 3) or (K, V, 3)

    Notes
    -----
    Each vertex's quaternions are put in the hemisphere of its heaviest bone before blending.
    """
    v = np.asarray(rest_vertices, dtype=float)
    w = np.asarray(weights, dtype=float)
    t = np.asarray(bone_transforms, dtype=float)
    single = t.ndim == 3
    t = t[None] if single else t
    qr = _quat_from_matrix(t[..., :3, :3])  # (K, J, 4) wxyz
    tq = np.concatenate([np.zeros(t.shape[:2] + (1,)), t[..., :3, 3]], axis=-1)
    qd = 0.5 * _quat_mul(tq, qr)
    pivot = np.argmax(w, axis=1)  # (V,)
    sign = np.sign(np.einsum("kjq,kvq->kvj", qr, qr[:, pivot]))
    sign[sign == 0] = 1.0
    ws = w[None] * sign  # (K, V, J)
    br = np.einsum("kvj,kjq->kvq", ws, qr)
    bd = np.einsum("kvj,kjq->kvq", ws, qd)
    norm = np.linalg.norm(br, axis=-1, keepdims=True)
    br, bd = br / norm, bd / norm
    conj = br * np.array([1.0, -1.0, -1.0, -1.0])
    trans = 2.0 * _quat_mul(bd, conj)[..., 1:]
    out = np.einsum("kvab,vb->kva", _matrix_from_quat(br), v) + trans
    return out[0] if single else out


def fit_weights(
    rest_vertices: np.ndarray,
    posed_vertices: np.ndarray,
    bone_transforms: np.ndarray,
    *,
    max_influences: int | None = 4,
    constraint_weight: float = 1.0e3,
    min_weight: float = 1.0e-6,
    candidates: int = 2,
) -> np.ndarray:
    """Fit linear-blend-skinning weights to example poses.

    Per vertex ``v`` solves ``min ||A_v w - b_v||`` subject to ``w >= 0``, ``sum(w) = 1`` (a
    heavily weighted row appended to the system) with ``scipy.optimize.nnls``, where column ``j``
    of ``A_v`` stacks ``T_kj [v, 1]`` over the K poses and ``b_v`` stacks the posed positions.
    Coordinates are first centred and scaled to unit size (an exact change of frame), so that
    the system is well conditioned.  Where the first fit uses more than ``max_influences``
    bones, sets drawn from its ``max_influences + candidates`` heaviest bones are refitted and
    the one with the smallest residual kept.

    Bones whose transforms are identical in every example pose (:func:`identical_bone_groups`)
    cannot be told apart by any fit: each such group is fitted as one bone and its weight given
    to the group's first bone (compare weights summed over the groups).

    Parameters
    ----------
    rest_vertices : ndarray of shape (V, 3)
    posed_vertices : ndarray of shape (K, V, 3)
    bone_transforms : ndarray of shape (K, J, 4, 4)
        Rest point -> posed point, per pose and bone.
    max_influences : int or None
        Most non-zero weights per vertex (None: no limit).
    constraint_weight : float
        Weight of the sum-to-one row, relative to one scaled coordinate row.
    min_weight : float
        Weights below this are set to zero before renormalising.
    candidates : int
        Extra heavy bones considered when the influence limit bites (0: keep the heaviest).

    Returns
    -------
    ndarray of shape (V, J)
        Non-negative weights, each row summing to 1 with at most ``max_influences`` non-zeros.

    Raises
    ------
    InputError
        If the shapes do not fit or the inputs are not finite.
    """
    v, p, t_all = _check_fit_inputs(rest_vertices, posed_vertices, bone_transforms)
    n_all = t_all.shape[1]
    limit = n_all if max_influences is None else int(max_influences)
    if limit < 1:
        raise InputError(f"fit_weights: max_influences must be >= 1, got {max_influences}")
    keep = np.array([g[0] for g in identical_bone_groups(t_all)])
    t = t_all[:, keep]
    n_v, n_j = len(v), len(keep)
    limit = min(limit, n_j)
    # exact change of frame x -> (x - c) / s applied to points and transforms
    centre = v.mean(axis=0)
    scale = float(np.sqrt(((v - centre) ** 2).sum(axis=1).mean())) or 1.0
    fwd = np.diag([1 / scale] * 3 + [1.0])
    fwd[:3, 3] = -centre / scale
    inv = np.linalg.inv(fwd)
    ts = fwd @ t @ inv  # (K, J, 4, 4)
    vs = (v - centre) / scale
    ps = (p - centre) / scale
    lam = float(constraint_weight)
    weights = np.zeros((n_v, n_j))
    chunk = max(1, 2_000_000 // max(1, t.shape[0] * 3 * n_j))
    for start in range(0, n_v, chunk):
        sl = slice(start, min(n_v, start + chunk))
        # columns: (K, J, n, 3) -> (n, 3K, J)
        n_k = ts.shape[0]
        rot = ts[:, :, :3, :3].reshape(-1, 3)  # (K J 3, 3), BLAS product below
        cols = (rot @ vs[sl].T).reshape(n_k, n_j, 3, -1) + ts[:, :, :3, 3][..., None]
        cols = cols.transpose(3, 0, 2, 1)  # (n, K, 3, J)
        n = cols.shape[0]
        # the systems with their sum-to-one row appended: (n, 3K + 1, J) and (n, 3K + 1)
        a_all = np.concatenate([cols.reshape(n, -1, n_j), np.full((n, 1, n_j), lam)], axis=1)
        b_all = np.concatenate([ps[:, sl].transpose(1, 0, 2).reshape(n, -1),
                                np.full((n, 1), lam)], axis=1)
        for i in range(n):
            weights[start + i] = _fit_one(a_all[i], b_all[i], limit, candidates, min_weight)
    out = np.zeros((n_v, n_all))
    out[:, keep] = weights
    return out


def identical_bone_groups(bone_transforms: np.ndarray, *, tolerance: float = 1e-9) -> list[list[int]]:
    """Groups of bones whose transforms are equal in every pose (indistinguishable by a fit).

    Parameters
    ----------
    bone_transforms : ndarray of shape (K, J, 4, 4)
    tolerance : float
        Largest entry-wise difference, relative to the largest translation magnitude (and 1).

    Returns
    -------
    list of list of int
        Every bone in exactly one group, groups ordered by their first (smallest) bone index.
    """
    t = np.asarray(bone_transforms, dtype=float)
    if t.ndim != 4 or t.shape[2:] != (4, 4):
        raise InputError(f"bone_transforms must have shape (K, J, 4, 4), got {t.shape}")
    flat = t[:, :, :3, :].transpose(1, 0, 2, 3).reshape(t.shape[1], -1)
    tol = tolerance * max(1.0, float(np.abs(t[:, :, :3, 3]).max(initial=0.0)))
    groups: list[list[int]] = []
    owner = -np.ones(t.shape[1], dtype=int)
    for j in range(t.shape[1]):
        if owner[j] >= 0:
            continue
        same = np.flatnonzero((np.abs(flat - flat[j]).max(axis=1) <= tol) & (owner < 0))
        owner[same] = len(groups)
        groups.append(same.tolist())
    return groups


def _fit_one(
    a_aug: np.ndarray, b_aug: np.ndarray, limit: int, candidates: int, min_weight: float
) -> np.ndarray:
    """Constrained NNLS for one vertex: ``a_aug`` (3K + 1, J), ``b_aug`` (3K + 1,) (the last
    row is the weighted sum-to-one row) -> weights (J,)."""
    n_j = a_aug.shape[1]
    w, _ = _nnls(a_aug, b_aug)
    w[w < min_weight] = 0.0
    nz = np.flatnonzero(w)
    if len(nz) > limit:
        order = np.argsort(-w)[: min(n_j, limit + max(0, candidates))]
        best, best_res = None, np.inf
        for subset in _subsets(order, limit):
            ws, res = _nnls(a_aug[:, subset], b_aug)
            if res < best_res:
                best, best_res = (subset, ws), res
        assert best is not None
        w = np.zeros(n_j)
        w[best[0]] = best[1]
        w[w < min_weight] = 0.0
    total = w.sum()
    if total <= 0:  # cannot happen with a positive constraint row; keep a valid row anyway
        w = np.zeros(n_j)
        w[int(np.argmax(a_aug[:-1].T @ b_aug[:-1]))] = 1.0
        return w
    return w / total


def _subsets(order: np.ndarray, limit: int) -> list[np.ndarray]:
    """The heaviest ``limit`` bones first, then every other ``limit``-subset of ``order``."""
    first = order[:limit]
    rest = [np.array(c) for c in combinations(order, limit) if set(c) != set(first)]
    return [first, *rest]


def _nnls(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    try:
        return nnls(a, b, maxiter=50 * a.shape[1])
    except RuntimeError:  # iteration limit on a degenerate system: fall back to clipped lstsq
        w = np.clip(np.linalg.lstsq(a, b, rcond=None)[0], 0, None)
        return w, float(np.linalg.norm(a @ w - b))


def _check_fit_inputs(
    rest_vertices: np.ndarray, posed_vertices: np.ndarray, bone_transforms: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(rest_vertices, dtype=float)
    p = np.asarray(posed_vertices, dtype=float)
    t = np.asarray(bone_transforms, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"fit_weights: rest_vertices must have shape (V, 3), got {v.shape}")
    if t.ndim != 4 or t.shape[2:] != (4, 4):
        raise InputError(f"fit_weights: bone_transforms must have shape (K, J, 4, 4), got {t.shape}")
    if p.shape != (t.shape[0], len(v), 3):
        raise InputError(
            f"fit_weights: posed_vertices must have shape ({t.shape[0]}, {len(v)}, 3), got {p.shape}"
        )
    for name, arr in (("rest_vertices", v), ("posed_vertices", p), ("bone_transforms", t)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"fit_weights: {name} holds NaN or infinite values")
    return v, p, t


def reorder_weights(
    weights: np.ndarray, bone_names: Sequence[str], target_names: Sequence[str], *,
    source: str = "model"
) -> np.ndarray:
    """Weight columns rearranged from ``bone_names`` order to ``target_names`` order.

    Parameters
    ----------
    weights : ndarray of shape (V, J)
    bone_names : sequence of str, length J
        Bones of the weight columns (e.g. ``SkinnedModel.bone_names``).
    target_names : sequence of str
        Wanted order (e.g. ``Skeleton.names``); every one must be among ``bone_names``.
    source : str
        What the weights belong to, for the error message.

    Returns
    -------
    ndarray of shape (V, len(target_names))
        Rows renormalised to sum to 1 when bones were dropped.

    Raises
    ------
    InputError
        If a target bone is not among ``bone_names``.
    """
    w = np.asarray(weights, dtype=float)
    names = list(bone_names)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise InputError(f"{source}: weights of shape {w.shape} do not match {len(names)} bones")
    missing = [n for n in target_names if n not in names]
    if missing:
        raise InputError(f"{source} has no bones {missing} (its bones: {names})")
    out = w[:, [names.index(n) for n in target_names]]
    total = out.sum(axis=1, keepdims=True)
    if len(target_names) < len(names):
        out = np.divide(out, total, out=np.zeros_like(out), where=total > 0)
    return out


# ============================================================================ errors
def bounding_box_diagonal(vertices: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``vertices`` (..., 3)."""
    pts = np.asarray(vertices, dtype=float).reshape(-1, 3)
    return float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))


def reconstruction_errors(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    bone_transforms: np.ndarray,
    posed_vertices: np.ndarray,
) -> np.ndarray:
    """Per pose and vertex, the distance between the LBS of ``weights`` and the given poses.

    Returns
    -------
    ndarray of shape (K, V)
    """
    t = np.asarray(bone_transforms, dtype=float)
    p = np.asarray(posed_vertices, dtype=float)
    if t.ndim == 3:
        t, p = t[None], p[None]
    return np.linalg.norm(lbs(rest_vertices, weights, t) - p, axis=-1)


def reconstruction_rmse(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    bone_transforms: np.ndarray,
    posed_vertices: np.ndarray,
    *,
    relative: bool = False,
) -> float:
    """Root-mean-square vertex error of ``lbs(rest, weights, transforms)`` against the poses.

    Parameters
    ----------
    relative : bool
        Divide by the bounding-box diagonal of the rest vertices.
    """
    err = reconstruction_errors(rest_vertices, weights, bone_transforms, posed_vertices)
    rmse = float(np.sqrt(np.mean(err**2)))
    return rmse / bounding_box_diagonal(rest_vertices) if relative else rmse


# ============================================================================ libigl files
def read_dmat(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a libigl ``.dmat`` matrix (text or binary variant).

    Text: first line ``cols rows``, then the values column-major.  Binary: first line ``0 0``,
    second line ``cols rows``, then little-endian float64 values column-major.

    Returns
    -------
    ndarray of shape (rows, cols)
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"dmat file not found: {p}")
    raw = p.read_bytes()
    first_end = raw.find(b"\n")
    try:
        head = [int(x) for x in raw[:first_end].split()]
        if len(head) != 2:
            raise ValueError("first line must hold two integers")
        if head == [0, 0]:
            second_end = raw.find(b"\n", first_end + 1)
            cols, rows = (int(x) for x in raw[first_end + 1 : second_end].split())
            body = raw[second_end + 1 :]
            if len(body) < rows * cols * 8:
                raise ValueError(f"binary body holds {len(body)} bytes, needs {rows * cols * 8}")
            values = np.frombuffer(body, dtype="<f8", count=rows * cols)
        else:
            cols, rows = head
            values = np.array(raw[first_end + 1 :].split(), dtype=float)
            if values.size != rows * cols:
                raise ValueError(f"holds {values.size} values, header says {rows}x{cols}")
    except ValueError as exc:
        raise InputError(f"dmat file {p} is not a libigl matrix: {exc}") from exc
    return values.reshape(cols, rows).T.copy()


def read_obj(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read the vertices and faces of a Wavefront ``.obj`` (polygons fan-triangulated).

    Returns
    -------
    vertices : ndarray of shape (V, 3)
    faces : ndarray of shape (F, 3)
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"mesh file not found: {p}")
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    for n, line in enumerate(p.read_text(errors="replace").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(tok.split("/")[0]) for tok in parts[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces.extend([idx[0], idx[i], idx[i + 1]] for i in range(1, len(idx) - 1))
        except ValueError as exc:
            raise InputError(f"mesh file {p}, line {n}: cannot read {line!r}") from exc
    v = np.asarray(verts, dtype=float).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not len(v) or not len(f) or f.min() < 0 or f.max() >= len(v):
        raise InputError(f"mesh file {p} has no valid triangles")
    return v, f


def model_from_libigl(
    mesh_path: str | os.PathLike[str],
    weights_path: str | os.PathLike[str],
    animation_path: str | os.PathLike[str],
    *,
    frames: int | Sequence[int] = 30,
) -> SkinnedModel:
    """A skinned model from libigl tutorial files: mesh, true weights and an LBS animation.

    Parameters
    ----------
    mesh_path : path-like
        ``.obj`` rest mesh.
    weights_path : path-like
        ``.dmat`` weights, shape (V, J).
    animation_path : path-like
        ``.dmat`` of shape (12 J, n_frames): one column a frame, the J transposed 4x3 affine bone
        matrices stacked (column-major), as multiplied by libigl's ``lbs_matrix``.
    frames : int or sequence of int
        How many frames to take, evenly spread over the animation, or which.

    Returns
    -------
    SkinnedModel
        Example poses are ``lbs(V, W, A_f)`` of the chosen frames.
    """
    v, f = read_obj(mesh_path)
    w = read_dmat(weights_path)
    anim = read_dmat(animation_path)
    n_j = w.shape[1]
    if w.shape[0] != len(v):
        raise InputError(f"weights file {weights_path}: {w.shape[0]} rows for {len(v)} vertices")
    if anim.shape[0] != 12 * n_j:
        raise InputError(
            f"animation file {animation_path}: {anim.shape[0]} rows, expected 12 x {n_j} bones"
        )
    if isinstance(frames, int):
        chosen = np.unique(np.linspace(0, anim.shape[1] - 1, min(frames, anim.shape[1])).round())
    else:
        chosen = np.asarray(frames)
    chosen = chosen.astype(int)
    if chosen.min() < 0 or chosen.max() >= anim.shape[1]:
        raise InputError(f"animation file {animation_path} has {anim.shape[1]} frames")
    # column layout: index c * 4J + 4 j + k holds M_j[c, k] (c: output coord, k: input coord),
    # i.e. igl.lbs_matrix(V, W) @ A[:, f].reshape(3, -1).T
    m = anim[:, chosen].T.reshape(len(chosen), 3, n_j, 4).transpose(0, 2, 1, 3)
    t = np.tile(np.eye(4), (len(chosen), n_j, 1, 1))
    t[:, :, :3, :] = m
    names = tuple(f"bone_{j:02d}" for j in range(n_j))
    return SkinnedModel(
        rest_vertices=v,
        faces=f,
        bone_names=names,
        parents=tuple([-1] * n_j),
        rest_transforms=np.tile(np.eye(4), (n_j, 1, 1)),
        pose_transforms=t,
        posed_vertices=lbs(v, w, t),
        true_weights=w,
        source=f"libigl mesh {mesh_path}",
    )


# ============================================================================ glTF
_GLTF_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_GLTF_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class _Gltf:
    """Accessor reading for one loaded glTF document."""

    def __init__(self, path: Path) -> None:
        import pygltflib

        self.path = path
        try:
            self.doc = pygltflib.GLTF2().load(str(path))
        except Exception as exc:  # pygltflib raises many kinds of error on bad files
            raise InputError(f"glTF file {path} could not be read: {exc}") from exc
        if self.doc is None:
            raise InputError(f"glTF file {path} could not be read")
        self._buffers: dict[int, bytes] = {}

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            buf = self.doc.buffers[index]
            if buf.uri is None:
                data = self.doc.binary_blob()
            elif buf.uri.startswith("data:"):
                data = base64.b64decode(buf.uri.split(",", 1)[1])
            else:
                file = self.path.parent / buf.uri
                if not file.exists():
                    raise InputError(f"glTF file {self.path}: buffer file {file} not found")
                data = file.read_bytes()
            if data is None:
                raise InputError(f"glTF file {self.path}: buffer {index} has no data")
            self._buffers[index] = data
        return self._buffers[index]

    def accessor(self, index: int) -> np.ndarray:
        """Values of accessor ``index`` as float or int array (count, ncomp); MAT4 -> (count,4,4)."""
        acc = self.doc.accessors[index]
        dtype = np.dtype(_GLTF_DTYPES[acc.componentType])
        ncomp = _GLTF_NCOMP[acc.type]
        if acc.bufferView is None:
            out = np.zeros((acc.count, ncomp), dtype=dtype)
        else:
            out = self._view(acc.bufferView, acc.byteOffset or 0, acc.count, ncomp, dtype)
        if acc.sparse is not None:
            sp = acc.sparse
            idx = self._view(
                sp.indices.bufferView, sp.indices.byteOffset or 0, sp.count, 1,
                np.dtype(_GLTF_DTYPES[sp.indices.componentType]),
            )[:, 0]
            vals = self._view(sp.values.bufferView, sp.values.byteOffset or 0, sp.count, ncomp, dtype)
            out = out.copy()
            out[idx.astype(np.int64)] = vals
        if acc.normalized and dtype.kind in "iu":
            out = np.maximum(out.astype(float) / np.iinfo(dtype).max, -1.0)
        elif dtype.kind == "f":
            out = out.astype(float)
        if acc.type == "MAT4":
            out = out.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major storage
        return out

    def _view(self, view_index: int, offset: int, count: int, ncomp: int, dtype: np.dtype) -> np.ndarray:
        view = self.doc.bufferViews[view_index]
        data = self.buffer(view.buffer)
        start = (view.byteOffset or 0) + offset
        elem = dtype.itemsize * ncomp
        stride = view.byteStride or elem
        if count and start + stride * (count - 1) + elem > len(data):
            raise InputError(f"glTF file {self.path}: buffer view {view_index} is truncated")
        arr = np.ndarray(
            shape=(count, ncomp), dtype=dtype, buffer=data, offset=start,
            strides=(stride, dtype.itemsize),
        )
        return np.array(arr)


def model_from_gltf(
    path: str | os.PathLike[str],
    *,
    frames: int = 30,
    times: str = "uniform",
    skin: int | None = None,
) -> SkinnedModel:
    """A skinned model from a rigged glTF 2.0 file, with example poses from its animations.

    Parameters
    ----------
    path : path-like
        ``.glb`` or ``.gltf``.
    frames : int
        Number of example poses, spread over all animations in proportion to their durations
        (at least one per animation).
    times : {"uniform", "keyframes"}
        "uniform": evenly spaced times from each animation's first to its last keyframe;
        "keyframes": the animation's own keyframe times (union over its channels), evenly
        thinned to its share of ``frames`` when there are more.
    skin : int or None
        Which skin to use (default: the first node with a mesh and a skin).

    Returns
    -------
    SkinnedModel
        Rest vertices are the mesh's POSITION values (bind space); pose transform of joint j is
        ``global(joint j) @ inverseBindMatrix_j``, as glTF skinning, so that the posed vertices
        are ``lbs(rest, true_weights, T)``.  Bone names are the joint node names.

    Raises
    ------
    InputError
        If the file has no skinned mesh, no animation, or an unsupported primitive mode.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"glTF file not found: {p}")
    g = _Gltf(p)
    doc = g.doc
    skinned = [i for i, n in enumerate(doc.nodes) if n.mesh is not None and n.skin is not None]
    if skin is not None:
        skinned = [i for i in skinned if doc.nodes[i].skin == skin]
    if not skinned:
        raise InputError(f"glTF file {p} has no skinned mesh node")
    node = doc.nodes[skinned[0]]
    sk = doc.skins[node.skin]
    joints = list(sk.joints)
    n_j = len(joints)
    ibm = (
        g.accessor(sk.inverseBindMatrices)
        if sk.inverseBindMatrices is not None
        else np.tile(np.eye(4), (n_j, 1, 1))
    )
    verts, faces, weights = _gltf_mesh(g, doc.meshes[node.mesh], n_j)
    parent_node = {c: i for i, n in enumerate(doc.nodes) for c in (n.children or [])}
    parents = []
    for jn in joints:
        a = parent_node.get(jn)
        while a is not None and a not in joints:
            a = parent_node.get(a)
        parents.append(-1 if a is None else joints.index(a))
    local_rest = {i: _node_trs(n) for i, n in enumerate(doc.nodes)}
    if times not in ("uniform", "keyframes"):
        raise InputError(f"model_from_gltf: times must be 'uniform' or 'keyframes', not {times!r}")
    poses = []
    for anim_index, t in _gltf_sample_times(g, frames, keyframes=times == "keyframes"):
        trs = {i: dict(v) for i, v in local_rest.items()}
        for ch in doc.animations[anim_index].channels:
            if ch.target.node is None or ch.target.path not in ("translation", "rotation", "scale"):
                continue
            sampler = doc.animations[anim_index].samplers[ch.sampler]
            key_t = g.accessor(sampler.input)[:, 0].astype(float)
            key_v = g.accessor(sampler.output).astype(float)
            trs[ch.target.node][ch.target.path] = _sample_channel(
                key_t, key_v, sampler.interpolation or "LINEAR", ch.target.path, t
            )
        glob = _global_matrices(doc, trs, parent_node)
        poses.append(np.stack([glob[jn] @ ibm[j] for j, jn in enumerate(joints)]))
    pose_t = np.stack(poses)
    rest_t = np.linalg.inv(ibm)  # joint frame -> bind (mesh) space
    names = tuple(doc.nodes[jn].name or f"joint_{j}" for j, jn in enumerate(joints))
    return SkinnedModel(
        rest_vertices=verts,
        faces=faces,
        bone_names=names,
        parents=tuple(parents),
        rest_transforms=rest_t,
        pose_transforms=pose_t,
        posed_vertices=lbs(verts, weights, pose_t),
        true_weights=weights,
        source=f"glTF file {p}",
    )


def _gltf_mesh(g: _Gltf, mesh: object, n_joints: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts, faces, weights = [], [], []
    offset = 0
    for prim in mesh.primitives:  # type: ignore[attr-defined]
        if prim.mode not in (None, 4):
            raise InputError(f"glTF file {g.path}: primitive mode {prim.mode} is not triangles")
        attrs = prim.attributes
        if attrs.POSITION is None:
            raise InputError(f"glTF file {g.path}: a primitive has no POSITION")
        v = g.accessor(attrs.POSITION)
        w = np.zeros((len(v), n_joints))
        found = False
        for s in range(8):
            ja, wa = getattr(attrs, f"JOINTS_{s}", None), getattr(attrs, f"WEIGHTS_{s}", None)
            if ja is None or wa is None:
                break
            found = True
            jv = g.accessor(ja).astype(np.int64)
            wv = g.accessor(wa).astype(float)
            if jv.max() >= n_joints:
                raise InputError(f"glTF file {g.path}: JOINTS_{s} refers to joint {jv.max()}")
            np.add.at(w, (np.repeat(np.arange(len(v)), jv.shape[1]), jv.ravel()), wv.ravel())
        if not found:
            raise InputError(f"glTF file {g.path}: a skinned primitive has no JOINTS_0 / WEIGHTS_0")
        total = w.sum(axis=1, keepdims=True)
        if np.any(total <= 0):
            raise InputError(f"glTF file {g.path}: some vertices have all-zero skin weights")
        idx = (
            g.accessor(prim.indices)[:, 0].astype(np.int64)
            if prim.indices is not None
            else np.arange(len(v))
        )
        verts.append(v)
        faces.append(idx.reshape(-1, 3) + offset)
        weights.append(w / total)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(weights)


def _node_trs(node: object) -> dict[str, np.ndarray]:
    """Local transform of a node as TRS (a ``matrix`` node keeps it under 'matrix')."""
    m = getattr(node, "matrix", None)
    if m is not None and not np.allclose(m, np.eye(4).ravel()):
        return {"matrix": np.asarray(m, dtype=float).reshape(4, 4).T}
    t = getattr(node, "translation", None)
    r = getattr(node, "rotation", None)
    s = getattr(node, "scale", None)
    return {
        "translation": np.asarray(t if t is not None else [0, 0, 0], dtype=float),
        "rotation": np.asarray(r if r is not None else [0, 0, 0, 1], dtype=float),  # xyzw
        "scale": np.asarray(s if s is not None else [1, 1, 1], dtype=float),
    }


def _trs_matrix(trs: dict[str, np.ndarray]) -> np.ndarray:
    if "matrix" in trs:  # glTF forbids animating a node given by a matrix
        return trs["matrix"]
    x, y, z, w = trs["rotation"] / np.linalg.norm(trs["rotation"])
    m = np.eye(4)
    m[:3, :3] = _matrix_from_quat(np.array([w, x, y, z])) * trs["scale"][None, :]
    m[:3, 3] = trs["translation"]
    return m


def _global_matrices(
    doc: object, trs: dict[int, dict[str, np.ndarray]], parent_node: dict[int, int]
) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}

    def glob(i: int) -> np.ndarray:
        if i not in out:
            local = _trs_matrix(trs[i])
            out[i] = glob(parent_node[i]) @ local if i in parent_node else local
        return out[i]

    for i in range(len(doc.nodes)):  # type: ignore[attr-defined]
        glob(i)
    return out


def _gltf_sample_times(g: _Gltf, frames: int, *, keyframes: bool) -> list[tuple[int, float]]:
    anims = g.doc.animations or []
    if not anims:
        raise InputError(f"glTF file {g.path} has no animation to take example poses from")
    keys = [np.unique(np.concatenate([g.accessor(s.input)[:, 0] for s in a.samplers]))
            for a in anims]
    durations = np.array([k[-1] - k[0] for k in keys])
    share = durations / durations.sum() if durations.sum() > 0 else np.full(len(anims), 1 / len(anims))
    counts = np.maximum(1, np.round(share * frames).astype(int))
    out = []
    for i, (k, n) in enumerate(zip(keys, counts, strict=True)):
        if keyframes:
            chosen = k[np.unique(np.linspace(0, len(k) - 1, min(n, len(k))).round().astype(int))]
        else:
            chosen = np.linspace(k[0], k[-1], n) if n > 1 else k[:1]
        out.extend((i, float(t)) for t in chosen)
    return out


def _sample_channel(
    key_t: np.ndarray, key_v: np.ndarray, interpolation: str, path: str, t: float
) -> np.ndarray:
    """Value of one animation channel at time ``t`` (clamped to the keyframe range)."""
    cubic = interpolation == "CUBICSPLINE"
    vals = key_v.reshape(len(key_t), 3, -1) if cubic else key_v.reshape(len(key_t), -1)
    if len(key_t) == 1 or t <= key_t[0]:
        out = vals[0, 1] if cubic else vals[0]
    elif t >= key_t[-1]:
        out = vals[-1, 1] if cubic else vals[-1]
    else:
        i = int(np.searchsorted(key_t, t, side="right") - 1)
        dt = key_t[i + 1] - key_t[i]
        u = (t - key_t[i]) / dt
        if interpolation == "STEP":
            out = vals[i]
        elif cubic:
            h = np.array([2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2])
            out = h[0] * vals[i, 1] + h[1] * dt * vals[i, 2] + h[2] * vals[i + 1, 1] + h[3] * dt * vals[i + 1, 0]
        elif path == "rotation":
            out = _slerp(vals[i], vals[i + 1], u)
        else:
            out = (1 - u) * vals[i] + u * vals[i + 1]
    out = np.asarray(out, dtype=float)
    if path == "rotation":
        out = out / np.linalg.norm(out)
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Shortest-path spherical interpolation of unit quaternions (any component order)."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


# ============================================================================ quaternions
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4) in (w, x, y, z) order."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) in (w, x, y, z) order."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) (w, x, y, z) of rotation matrices (..., 3, 3), w >= 0."""
    r = np.asarray(r, dtype=float)
    tr = np.trace(r, axis1=-2, axis2=-1)
    # four candidate (unnormalised) quaternions; pick the best-conditioned one per matrix
    cand = np.stack(
        [
            np.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + 2 * r[..., 0, 0] - tr, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 + 2 * r[..., 1, 1] - tr, r[..., 1, 2] + r[..., 2, 1]], -1),
            np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 + 2 * r[..., 2, 2] - tr], -1),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    diag = np.stack([tr, r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)
