# Stage 0: expand each phantom subject into scans, skeleton, landmarks, seeds and ground truth.
# One rule per phantom subject, since each declares its own list of pose files.

PHANTOM_DEFAULTS = phantom_defaults()

for _sid, _subject in SUBJECTS.items():
    if _subject.phantom is None:
        continue

    rule:
        name:
            f"make_phantom_{_sid}"
        output:
            poses=list(_subject.poses.values()),
            skeleton=_subject.skeleton,
            landmarks=_subject.landmarks,
            seeds=_subject.seeds,
            transforms=f"{_subject.truth}/transforms.json",
            joints=f"{_subject.truth}/joints.json",
            labels=[f"{_subject.truth}/labels-{p}.nii.gz" for p in _subject.poses],
            body=[f"{_subject.truth}/body-{p}.nii.gz" for p in _subject.poses],
        params:
            preset=_subject.phantom["preset"],
            seed=_subject.phantom["seed"],
            n_poses=_subject.phantom["poses"],
            # only when not the default, so that the params (a rerun trigger) of existing phantoms stay as they were
            **{key: _subject.phantom[key] for key in ("voxel_scale", "snr", "bias")
               if _subject.phantom.get(key, PHANTOM_DEFAULTS[key]) != PHANTOM_DEFAULTS[key]},
            out_dir=lambda wildcards, output: str(Path(output.skeleton).parent),
        log:
            log_path(_sid, "make_phantom"),
        benchmark:
            bench_path(_sid, "make_phantom")
        threads: 1
        resources:
            mem_mb=4000,
            runtime=10,
        group:
            "subject"
        conda:
            "../envs/volpipe.yaml"
        script:
            "../scripts/make_phantom.py"
