"""Snakemake script of rule plot_animation: hands the job to volpipe.stages.plot_animation."""

from volpipe.stages import plot_animation, run_from_snakemake

run_from_snakemake(snakemake, plot_animation)  # noqa: F821 - injected by Snakemake
