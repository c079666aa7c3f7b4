"""Snakemake script of rule describe_bones: hands the job to volpipe.stages.describe_bones."""

from volpipe.stages import describe_bones, run_from_snakemake

run_from_snakemake(snakemake, describe_bones)  # noqa: F821 - injected by Snakemake
