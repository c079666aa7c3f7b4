"""Snakemake script of rule align_model: hands the job to volpipe.stages.align_model."""

from volpipe.stages import align_model, run_from_snakemake

run_from_snakemake(snakemake, align_model)  # noqa: F821 - injected by Snakemake
