"""Snakemake script of rule compute_weights: hands the job to volpipe.stages.compute_weights."""

from volpipe.stages import compute_weights, run_from_snakemake

run_from_snakemake(snakemake, compute_weights, lists=("scans", "registrations"))  # noqa: F821 - injected by Snakemake
