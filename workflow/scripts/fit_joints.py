"""Snakemake script of rule fit_joints: hands the job to volpipe.stages.fit_joints."""

from volpipe.stages import fit_joints, run_from_snakemake

run_from_snakemake(snakemake, fit_joints, lists=["registrations"])  # noqa: F821 - injected by Snakemake
