# Helpers shared by all the .smk files: validated config, subjects, input functions, targets.
import json
from pathlib import Path

from snakemake.utils import validate

from volpipe.config import check_duplicate_keys, phantom_defaults, resolve_subjects, validate_config

for _configfile in workflow.configfiles:
    check_duplicate_keys(_configfile)
config.update(validate_config(config))  # clear messages naming the key; defaults filled
validate(config, "../schemas/config.schema.yaml", set_default=True)

RESULTS = config["results"]
SUBJECTS = resolve_subjects(config)


def subject_dir(subject):
    return f"{RESULTS}/{subject}"


def log_path(subject, name):
    return f"{RESULTS}/{subject}/logs/{name}.log"


def bench_path(subject, name):
    return f"{RESULTS}/benchmarks/{subject}/{name}.tsv"


def pose_scan(wildcards):
    subject = SUBJECTS[wildcards.subject]
    if wildcards.pose not in subject.poses:
        raise ValueError(f"subject {wildcards.subject!r} has no pose {wildcards.pose!r}")
    return subject.poses[wildcards.pose]


def base_scan(wildcards):
    subject = SUBJECTS[wildcards.subject]
    return subject.poses[subject.base_pose]


def skeleton_file(wildcards):
    return SUBJECTS[wildcards.subject].skeleton


def optional_input(attribute):
    """Input function returning the subject's optional file (or nothing)."""

    def _get(wildcards):
        value = getattr(SUBJECTS[wildcards.subject], attribute)
        return [value] if value else []

    return _get


def truth_file(name):
    """Input function for a ground-truth file (phantom subjects), or nothing."""

    def _get(wildcards):
        truth = SUBJECTS[wildcards.subject].truth
        if not truth:
            return []
        return [f"{truth}/{name.format(**wildcards)}"]

    return _get


def registration_files(wildcards):
    subject = SUBJECTS[wildcards.subject]
    return [f"{RESULTS}/{subject.id}/registration/{p}.json" for p in subject.poses]


def animations():
    return dict(config.get("animations", {}))


def all_targets():
    targets = [f"{RESULTS}/provenance.json"]
    for sid, subject in SUBJECTS.items():
        root = subject_dir(sid)
        targets += [
            f"{root}/segmentation/labels.nii.gz",
            f"{root}/bones",
            f"{root}/skeleton.json",
            f"{root}/weights.zarr",
        ]
        targets += [f"{root}/registration/{p}.json" for p in subject.poses]
        targets += [f"{root}/reposed/{p}.json" for p in subject.other_poses]
        if len(subject.other_poses) >= 2:  # leaving one out leaves another to fit the joints from
            targets += [f"{root}/validation/leave-one-out.json", f"{root}/qc/leave-one-out.png"]
        targets += [f"{root}/animation/{name}.gif" for name in animations()]
        targets += [f"{root}/qc/{name}.png" for name in ("segmentation", "skeleton", "weights")]
        targets += [f"{root}/qc/registration-{p}.png" for p in subject.other_poses]
        targets += [f"{root}/qc/reposed-{p}.png" for p in subject.other_poses]
        targets += [f"{root}/qc/animation-{name}.png" for name in animations()]
    return targets
