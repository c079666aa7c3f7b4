"""Snakemake script of rule plot_registration: hands the job to volpipe.stages.plot_registration."""

from volpipe.stages import plot_registration, run_from_snakemake

run_from_snakemake(snakemake, plot_registration)  # noqa: F821 - injected by Snakemake
