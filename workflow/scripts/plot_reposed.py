"""Snakemake script of rule plot_reposed: hands the job to volpipe.stages.plot_reposed."""

from volpipe.stages import plot_reposed, run_from_snakemake

run_from_snakemake(snakemake, plot_reposed)  # noqa: F821 - injected by Snakemake
