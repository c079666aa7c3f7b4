"""Snakemake script of rule write_provenance: hands the job to volpipe.stages.write_provenance."""

from volpipe.stages import run_from_snakemake, write_provenance

run_from_snakemake(snakemake, write_provenance)  # noqa: F821 - injected by Snakemake
