"""Snakemake script of rule render_animation: hands the job to volpipe.stages.render_animation."""

from volpipe.stages import render_animation, run_from_snakemake

run_from_snakemake(snakemake, render_animation)  # noqa: F821 - injected by Snakemake
