"""Snakemake script of rule repose_scan: hands the job to volpipe.stages.repose_scan."""

from volpipe.stages import repose_scan, run_from_snakemake

run_from_snakemake(snakemake, repose_scan)  # noqa: F821 - injected by Snakemake
