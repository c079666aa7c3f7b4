"""Snakemake script of rule plot_skeleton: hands the job to volpipe.stages.plot_skeleton."""

from volpipe.stages import plot_skeleton, run_from_snakemake

run_from_snakemake(snakemake, plot_skeleton)  # noqa: F821 - injected by Snakemake
