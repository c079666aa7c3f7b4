"""Snakemake script of rule repose_scan: hands the job to volpipe.stages.repose_scan.

The dask scheduler address is not a rule param: it says where the job runs, not what it computes.
"""

from volpipe.stages import repose_scan, run_from_snakemake

smk = snakemake  # noqa: F821 - injected by Snakemake
run_from_snakemake(smk, repose_scan, extra={"scheduler": smk.config["deform"].get("scheduler")})
