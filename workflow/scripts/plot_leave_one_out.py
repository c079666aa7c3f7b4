"""Snakemake script of rule plot_leave_one_out: hands the job to volpipe.stages.plot_leave_one_out."""

from volpipe.stages import plot_leave_one_out, run_from_snakemake

run_from_snakemake(snakemake, plot_leave_one_out)  # noqa: F821 - injected by Snakemake
