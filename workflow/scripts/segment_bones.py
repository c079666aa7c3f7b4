"""Snakemake script of rule segment_bones: hands the job to volpipe.stages.segment_bones."""

from volpipe.stages import run_from_snakemake, segment_bones

run_from_snakemake(snakemake, segment_bones)  # noqa: F821 - injected by Snakemake
