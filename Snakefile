# volpipe: animatable volumes from MRI scans of an articulated body part in a few poses.
# This file is a table of contents; the rules live in workflow/rules, the algorithms in src/volpipe.
from snakemake.utils import min_version

min_version("8.20")


# the built-in subject's config, unless the user gives their own (--configfile): Snakemake would
# merge the two, so that the phantom subject and the default animations always ran beside the
# user's; every key missing from a config gets its default from workflow/schemas
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


include: "workflow/rules/common.smk"


wildcard_constraints:
    subject="|".join(sorted(SUBJECTS)),
    pose=r"[A-Za-z0-9][A-Za-z0-9_.-]*",
    animation=r"[A-Za-z0-9][A-Za-z0-9_.-]*",


include: "workflow/rules/phantom.smk"
include: "workflow/rules/segment.smk"
include: "workflow/rules/register.smk"
include: "workflow/rules/joints.smk"
include: "workflow/rules/weights.smk"
include: "workflow/rules/deform.smk"
include: "workflow/rules/render.smk"
include: "workflow/rules/qc.smk"
include: "workflow/rules/provenance.smk"


rule all:
    default_target: True
    input:
        all_targets(),
