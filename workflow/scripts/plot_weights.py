"""Snakemake script of rule plot_weights: hands the job to volpipe.stages.plot_weights."""

from volpipe.stages import plot_weights, run_from_snakemake

run_from_snakemake(snakemake, plot_weights)  # noqa: F821 - injected by Snakemake
