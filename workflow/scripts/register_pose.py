"""Snakemake script of rule register_pose: hands the job to volpipe.stages.register_pose."""

from volpipe.stages import register_pose, run_from_snakemake

run_from_snakemake(snakemake, register_pose)  # noqa: F821 - injected by Snakemake
