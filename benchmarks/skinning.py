"""Benchmark of the surface weight fit (volpipe.skinning.fit_weights) and the model alignment.

    python benchmarks/skinning.py                    # all sections
    python benchmarks/skinning.py --only speed       # 10k vertices x 16 bones x 25 poses, target <= 5 s
    python benchmarks/skinning.py --only data        # elephant + fox (needs ../shared/data)
    python benchmarks/skinning.py --only hand        # built-in hand: DQS poses fitted by LBS
    python benchmarks/skinning.py --only align       # hand model -> phantom skin

Figures printed:

* speed: wall time of ``fit_weights`` on a random rigid rig with 4 true influences per vertex
  (best of ``--repeat``), and its largest weight error;
* data: elephant (libigl tutorial, 40 of 457 frames): largest error of the weights summed over
  groups of bones that move identically (the identifiable quantity), and reconstruction RMSE
  relative to the bounding-box diagonal, without influence limit and with 4; Khronos Fox
  (30 frames sampled over its 3 animations): relative RMSE and largest weight error;
* hand: relative RMSE of the LBS fit to the dual-quaternion poses, against LBS of the true
  weights, on the fitted poses and on 20 unseen poses;
* align: mean / max distance of the aligned hand model to the phantom's true skin (mm, voxels),
  and of the true skin to the aligned mesh (coverage), with the body mask estimated by
  ``volpipe.segment.body_mask`` and landmarks from the phantom, from ``propose_landmarks``
  (bone summaries of the true labels, true joint centres; also compared with the phantom's
  landmarks), and with the articulated pre-pose (``HandPoser``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from volpipe.skinning import (
    fit_weights,
    identical_bone_groups,
    lbs,
    model_from_gltf,
    model_from_libigl,
    reconstruction_rmse,
)
from volpipe.spatial import rigid_matrix, rotation_matrix

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def speed(n_v: int = 10_000, n_j: int = 16, n_k: int = 25, repeat: int = 2) -> None:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(n_v, 3)) * 50.0
    w = np.zeros((n_v, n_j))
    for i in range(n_v):
        idx = rng.choice(n_j, size=4, replace=False)
        w[i, idx] = rng.dirichlet(np.ones(4))
    t = np.array([[rigid_matrix(rotation_matrix(rng.normal(size=3), rng.uniform(0.1, 1.0)),
                                rng.normal(size=3) * 20.0) for _ in range(n_j)] for _ in range(n_k)])
    p = lbs(v, w, t)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fit = fit_weights(v, p, t, max_influences=4)
        times.append(time.perf_counter() - t0)
    print(f"speed: fit_weights {n_v} vertices x {n_j} bones x {n_k} poses: "
          f"{min(times):.2f} s (best of {repeat}; target <= 5 s); max |w - w_true| = "
          f"{np.abs(fit - w).max():.2e}")


def data() -> None:
    d = DATA / "libigl-tutorial"
    if (d / "elephant.obj").exists():
        m = model_from_libigl(d / "elephant.obj", d / "elephant-weights.dmat",
                              d / "elephant-anim.dmat", frames=40)
        groups = identical_bone_groups(m.pose_transforms)
        for limit in (None, 4):
            t0 = time.perf_counter()
            fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms,
                              max_influences=limit)
            dt = time.perf_counter() - t0
            gerr = max(np.abs(fit[:, g].sum(1) - m.true_weights[:, g].sum(1)).max() for g in groups)
            rel = reconstruction_rmse(m.rest_vertices, fit, m.pose_transforms, m.posed_vertices,
                                      relative=True)
            print(f"elephant ({m.n_vertices} v, {m.n_bones} bones, {m.n_poses} frames, "
                  f"max_influences={limit}): {dt:.2f} s, max group-summed |w - w_true| = "
                  f"{gerr:.2e} (target <= 0.01), max per-bone |w - w_true| = "
                  f"{np.abs(fit - m.true_weights).max():.3f}, RMSE / diagonal = {rel:.2e} "
                  f"(target <= 1e-3)")
        print(f"elephant: bones moving identically in every frame: "
              f"{[g for g in groups if len(g) > 1]}")
    else:
        print("elephant: data absent, skipped")
    fox = DATA / "khronos-fox" / "Fox.glb"
    if fox.exists():
        m = model_from_gltf(fox, frames=30)
        t0 = time.perf_counter()
        fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms)
        dt = time.perf_counter() - t0
        rel = reconstruction_rmse(m.rest_vertices, fit, m.pose_transforms, m.posed_vertices,
                                  relative=True)
        print(f"fox ({m.n_vertices} v, {m.n_bones} joints, {m.n_poses} frames): {dt:.2f} s, "
              f"RMSE / diagonal = {rel:.2e} (target <= 1e-3), max |w - w_true| = "
              f"{np.abs(fit - m.true_weights).max():.2e}")
    else:
        print("fox: data absent, skipped")


def hand() -> None:
    from volpipe.handmodel import builtin_hand_model

    t0 = time.perf_counter()
    m = builtin_hand_model()
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = fit_weights(m.rest_vertices, m.posed_vertices, m.pose_transforms)
    dt = time.perf_counter() - t0
    unseen = builtin_hand_model(n_poses=20, seed=1)
    row = []
    for label, mm in (("fitted poses", m), ("unseen poses", unseen)):
        for wname, w in (("fit", fit), ("true", m.true_weights)):
            row.append(f"{label} {wname} {reconstruction_rmse(mm.rest_vertices, w, mm.pose_transforms, mm.posed_vertices, relative=True):.2e}")
    print(f"hand: {m.n_vertices} v, {m.n_bones} bones, {m.n_poses} DQS poses; build {build:.2f} s, "
          f"fit {dt:.2f} s; RMSE / diagonal (LBS of weights vs DQS poses): " + ", ".join(row))


def align(presets: tuple[str, ...] = ("small",)) -> None:
    try:
        from volpipe.phantom import make_phantom
        from volpipe.segment import body_mask
    except ImportError:
        print("align: volpipe.phantom / volpipe.segment absent, skipped")
        return
    from volpipe.align import align_model, propose_landmarks, skin_surface, surface_distances
    from volpipe.handmodel import HandPoser, builtin_hand_model

    m = builtin_hand_model()
    for preset in presets:
        ph = make_phantom(preset, n_poses=2)
        base = ph.base_pose
        body = body_mask(ph.images[base])
        sets = {"phantom landmarks": ph.landmarks}
        try:
            from volpipe.bones import bone_summaries

            summaries = bone_summaries(ph.labels[base], ph.skeleton)
            joints = {"joints": ph.joints}
            proposed = propose_landmarks(summaries, joints, body)
            sets["proposed landmarks"] = proposed
            shared = sorted(set(proposed) & set(ph.landmarks))
            err = np.array([np.linalg.norm(proposed[n] - ph.landmarks[n]) for n in shared])
            print(f"propose_landmarks {preset} vs the phantom's true skin landmarks "
                  f"({len(shared)} shared names): median {np.median(err):.2f} mm, max "
                  f"{err.max():.2f} mm ({shared[int(np.argmax(err))]})")
        except ImportError:
            pass
        true_surface = skin_surface(ph.body[base])
        runs = [(name, lm, None) for name, lm in sets.items()]
        runs.append(("phantom landmarks, HandPoser", ph.landmarks, HandPoser(m)))
        for name, lm, poser in runs:
            t0 = time.perf_counter()
            r = align_model(m.rest_vertices, m.faces, m.landmarks, lm, body, poser=poser)
            dt = time.perf_counter() - t0
            mm, vox = surface_distances(r.vertices, ph.body[base], surface=true_surface)
            back, bvox = surface_distances(true_surface[0], ph.body[base],
                                           surface=(r.vertices, r.faces))
            print(f"align {preset} ({name}, {len(r.landmark_names)} matched): {dt:.2f} s; to the "
                  f"true skin: mean {mm.mean():.3f} mm = {vox.mean():.3f} voxels (target <= 1), "
                  f"max {mm.max():.2f} mm; TPS alone mean {r.tps_mean_distance_mm:.2f} mm; "
                  f"true skin -> aligned mesh: mean {back.mean():.3f} mm, p95 "
                  f"{np.percentile(back, 95):.2f} mm, max {back.max():.2f} mm; flipped triangles "
                  f"{r.flipped_fraction:.4f}")
        # imprecise landmarks: the phantom's, each moved by N(0, sigma^2 I)
        for sigma in (1.0, 2.0):
            rows = []
            for draw in range(4):
                rng = np.random.default_rng(draw)
                noisy = {k: p + rng.normal(scale=sigma, size=3) for k, p in ph.landmarks.items()}
                r = align_model(m.rest_vertices, m.faces, m.landmarks, noisy, body)
                mm, vox = surface_distances(r.vertices, ph.body[base], surface=true_surface)
                back, _ = surface_distances(true_surface[0], ph.body[base],
                                            surface=(r.vertices, r.faces))
                rows.append((vox.mean(), np.percentile(back, 95), r.flipped_fraction))
            worst = np.max(np.array(rows), axis=0)
            print(f"align {preset} (phantom landmarks + {sigma} mm noise, 4 draws): worst mean "
                  f"{worst[0]:.3f} voxels, worst coverage p95 {worst[1]:.2f} mm, worst flipped "
                  f"{worst[2]:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["speed", "data", "hand", "align"])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--presets", nargs="+", default=["small"],
                        help="phantom presets for the alignment (small, paper)")
    args = parser.parse_args()
    if args.only in (None, "speed"):
        speed(repeat=args.repeat)
    if args.only in (None, "data"):
        data()
    if args.only in (None, "hand"):
        hand()
    if args.only in (None, "align"):
        align(tuple(args.presets))


if __name__ == "__main__":
    main()
