"""Snakemake script of rule make_phantom: hands the job to volpipe.stages.make_phantom."""

from volpipe.stages import make_phantom, run_from_snakemake

run_from_snakemake(snakemake, make_phantom)  # noqa: F821 - injected by Snakemake
