"""The ``volpipe`` command: runs the Snakemake workflow and exposes the stages outside it.

Examples
--------
::

    volpipe run                      # the whole workflow on config/config.yaml
    volpipe run --dry-run            # what would run
    volpipe run --configfile my.yaml -- --keep-going
    volpipe run --resume             # after a killed run: unlock, rerun incomplete jobs
    volpipe report                   # snakemake --report <results>/report.html
    volpipe phantom out/ --preset small --seed 0 --poses 5
    volpipe pose results/phantom my-pose.yaml posed.nii.gz
    volpipe animate results/phantom config/animations/fist.yaml out/fist
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "find_snakefile", "snakemake_command"]


def find_snakefile(start: str | os.PathLike[str] | None = None) -> Path:
    """The workflow's Snakefile: in the working directory, else in the volpipe source checkout."""
    here = Path(start or Path.cwd())
    if (here / "Snakefile").exists():
        return here / "Snakefile"
    checkout = Path(__file__).resolve().parents[2] / "Snakefile"
    if checkout.exists():
        return checkout
    raise SystemExit(
        "volpipe: no Snakefile in the working directory or beside the volpipe sources; run from "
        "the volpipe project folder"
    )


def snakemake_command(
    *,
    snakefile: Path,
    configfile: str | None = None,
    dry_run: bool = False,
    cores: str | None = None,
    profile: str | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """The Snakemake command line that ``volpipe run`` executes."""
    root = snakefile.parent
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile)]
    profile_dir = Path(profile) if profile else root / "profiles" / "default"
    if profile_dir.exists():
        cmd += ["--profile", str(profile_dir)]
    if configfile:
        cmd += ["--configfile", configfile]
    if cores:
        cmd += ["--cores", cores]
    if dry_run:
        cmd += ["--dry-run"]
    cmd += list(extra)
    return cmd


def _cmd_run(args: argparse.Namespace) -> int:
    snakefile = find_snakefile()
    if args.resume:
        # a killed run leaves its lock behind; --resume says no other run uses this folder
        unlock = snakemake_command(snakefile=snakefile, configfile=args.configfile,
                                   profile=args.profile, extra=["--unlock"])
        print("+ " + " ".join(unlock), file=sys.stderr, flush=True)
        code = subprocess.call(unlock)
        if code:
            return code
    cmd = snakemake_command(snakefile=snakefile, configfile=args.configfile,
                            dry_run=args.dry_run, cores=args.cores, profile=args.profile,
                            extra=args.snakemake_args)
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    return subprocess.call(cmd)


def _cmd_report(args: argparse.Namespace) -> int:
    from volpipe.config import load_config

    snakefile = find_snakefile()
    config = load_config(args.configfile or snakefile.parent / "config" / "config.yaml")
    results = config["results"]
    for i, arg in enumerate(args.snakemake_args):  # --config results=... overrides the file
        if arg.startswith("results="):
            results = arg.split("=", 1)[1]
        elif arg == "--config" and i + 1 < len(args.snakemake_args) and args.snakemake_args[i + 1].startswith("results="):
            results = args.snakemake_args[i + 1].split("=", 1)[1]
    out = args.out or f"{results}/report.html"
    cmd = snakemake_command(snakefile=snakefile, configfile=args.configfile, profile=args.profile,
                            extra=["--report", out, *args.snakemake_args])
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    code = subprocess.call(cmd)
    if code == 0:
        print(out)
    return code


def _cmd_phantom(args: argparse.Namespace) -> int:
    from volpipe.stages import logging_to, make_phantom

    with logging_to(None):
        make_phantom(out_dir=args.out_dir, preset=args.preset, seed=args.seed, n_poses=args.poses)
    return 0


def _subject_files(subject_dir: Path) -> dict[str, Path]:
    files = {
        "skeleton": subject_dir / "skeleton.json",
        "weights": subject_dir / "weights.zarr",
        "registration": subject_dir / "registration",
    }
    for name, path in files.items():
        if not path.exists():
            raise SystemExit(f"volpipe: {subject_dir} has no {path.name} ({name}); run the workflow first")
    return files


def _base_scan(subject_dir: Path, args: argparse.Namespace) -> str:
    from volpipe.io import read_json

    if args.base:
        return args.base
    skeleton = read_json(subject_dir / "skeleton.json", what="skeleton.json")
    base_pose = skeleton["base_pose"]
    phantom_scan = subject_dir / "phantom" / "poses" / f"{base_pose}.nii.gz"
    if phantom_scan.exists():
        return str(phantom_scan)
    raise SystemExit("volpipe: give the base pose scan with --base")


def _cmd_pose(args: argparse.Namespace) -> int:
    from volpipe import deform, kinematics
    from volpipe.io import read_image, read_json, write_image
    from volpipe.segment import air_level, body_mask
    from volpipe.stages import logging_to
    from volpipe.weights import read_weights

    subject_dir = Path(args.subject_dir)
    files = _subject_files(subject_dir)
    with logging_to(None):
        skeleton = read_json(files["skeleton"], what="skeleton.json")
        angles = kinematics.read_pose(args.pose, skeleton)
        transforms = kinematics.pose_from_angles(skeleton, angles)
        base = read_image(_base_scan(subject_dir, args), what="base pose scan")
        body = body_mask(base)  # as repose_scan and render_animation: tissue wins over air where it folds
        result = deform.deform_volume(base, read_weights(files["weights"]), transforms, blend=args.blend,
                                      body=body, default=air_level(base, body), method=args.method)
        write_image(result.image, args.out)
        if args.valid:
            write_image(result.valid, args.valid)  # uint8: 1 with a pre-image, 0 without
    print(args.out)
    return 0


def _cmd_animate(args: argparse.Namespace) -> int:
    from volpipe.stages import logging_to, render_animation

    subject_dir = Path(args.subject_dir)
    files = _subject_files(subject_dir)
    out = Path(args.out)
    with logging_to(None):
        render_animation(base=_base_scan(subject_dir, args), weights=files["weights"],
                         skeleton=files["skeleton"], animation=args.animation,
                         out_frames=out, out_movie=out.with_suffix(".gif"),
                         deform={"blend": args.blend, "method": args.method},
                         render={"size": [args.size, args.size], "mp4": args.mp4})
    print(out.with_suffix(".gif"))
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="volpipe", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the Snakemake workflow (arguments after -- go to Snakemake)")
    run.add_argument("--configfile", help="config YAML (default: config/config.yaml)")
    run.add_argument("-n", "--dry-run", action="store_true", help="only show what would run")
    run.add_argument("--cores", help="cores to use (default: the profile's)")
    run.add_argument("--profile", help="Snakemake profile folder (default: profiles/default)")
    run.add_argument("--resume", action="store_true",
                     help="after a killed run: remove its stale lock, then rerun (incomplete jobs rerun)")
    run.add_argument("snakemake_args", nargs=argparse.REMAINDER, help="more Snakemake arguments")
    run.set_defaults(func=_cmd_run)

    report = sub.add_parser("report", help="write the self-contained HTML QC report")
    report.add_argument("--configfile")
    report.add_argument("--profile")
    report.add_argument("--out", help="report path (default: <results>/report.html)")
    report.add_argument("snakemake_args", nargs=argparse.REMAINDER, help="more Snakemake arguments")
    report.set_defaults(func=_cmd_report)

    ph = sub.add_parser("phantom", help="write a synthetic hand phantom subject")
    ph.add_argument("out_dir")
    ph.add_argument("--preset", default="small", choices=["small", "paper"])
    ph.add_argument("--seed", type=int, default=0)
    ph.add_argument("--poses", type=int, default=5)
    ph.set_defaults(func=_cmd_phantom)

    pose = sub.add_parser("pose", help="pose a processed subject with joint angles (YAML)")
    pose.add_argument("subject_dir", help="<results>/<subject>")
    pose.add_argument("pose", help="pose YAML: {joints: {<joint>: {flexion: deg, ...}}}")
    pose.add_argument("out", help="output image (.nii.gz)")
    pose.add_argument("--base", help="base pose scan (default: the phantom's)")
    pose.add_argument("--blend", default="linear", choices=["linear", "dq"])
    pose.add_argument("--method", default="scan", choices=["scan", "fixed-point"],
                      help="how the pre-images are found (volpipe.deform.deform_volume's method)")
    pose.add_argument("--valid", help="also write the mask (uint8) of the output voxels with a pre-image here; "
                                      "the others hold the base scan's air level")
    pose.set_defaults(func=_cmd_pose)

    anim = sub.add_parser("animate", help="render an animation file for a processed subject")
    anim.add_argument("subject_dir", help="<results>/<subject>")
    anim.add_argument("animation", help="animation YAML")
    anim.add_argument("out", help="output folder of frames; the GIF goes beside it")
    anim.add_argument("--base", help="base pose scan (default: the phantom's)")
    anim.add_argument("--blend", default="linear", choices=["linear", "dq"])
    anim.add_argument("--method", default="scan", choices=["scan", "fixed-point"],
                      help="how the pre-images are found (volpipe.deform.deform_volume's method)")
    anim.add_argument("--size", type=int, default=256)
    anim.add_argument("--mp4", action="store_true", help="also write an MP4")
    anim.set_defaults(func=_cmd_animate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``volpipe`` command."""
    from volpipe.io import InputError

    args = _parser().parse_args(argv)
    if getattr(args, "snakemake_args", None) and args.snakemake_args[0] == "--":
        args.snakemake_args = args.snakemake_args[1:]
    try:
        return int(args.func(args))
    except InputError as exc:
        print(f"volpipe: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
