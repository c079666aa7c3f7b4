"""Snakemake script of rule leave_one_out: hands the job to volpipe.stages.leave_one_out."""

from volpipe.stages import leave_one_out, run_from_snakemake

run_from_snakemake(snakemake, leave_one_out, lists=("scans", "registrations", "true_labels"))  # noqa: F821 - injected by Snakemake
