"""Snakemake script of rule plot_segmentation: hands the job to volpipe.stages.plot_segmentation."""

from volpipe.stages import plot_segmentation, run_from_snakemake

run_from_snakemake(snakemake, plot_segmentation)  # noqa: F821 - injected by Snakemake
