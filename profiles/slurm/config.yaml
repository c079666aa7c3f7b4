# Snakemake profile for a Slurm cluster (snakemake-executor-plugin-slurm >= 2.0).
#   snakemake --profile profiles/slurm [--configfile ...]
# Runtime settings only (the config holds the science).  Site settings such as the account or
# partition go in default-resources (slurm_account: ..., slurm_partition: ...) or a site profile;
# without slurm_account, sbatch uses the user's default account (plugin 2.8.0's own guess via
# sacct fails with "sacct: invalid option -- '1'" and it goes on without -A).
executor: slurm
jobs: 100                  # Slurm jobs in flight at a time
latency-wait: 60           # shared file systems can show outputs late
rerun-incomplete: true
rerun-triggers: [mtime, params, input, software-env]
keep-going: true           # one failed subject does not stop the others
printshellcmds: true
show-failed-logs: true
retries: 1                 # one resubmission (node failure, preemption)
# Resources for any rule that does not declare its own (every volpipe rule does).
default-resources:
  mem_mb: 2000
  runtime: 30              # minutes
# Every per-subject rule declares group "subject": all jobs of one subject run in one Slurm job
# (one queue wait per subject instead of ~15, intermediate files stay on one node's view), and
# Snakemake runs them inside it in parallel on the allocation.  subject=1: one subject per Slurm
# job, subjects in parallel; raise it (subject=4) to pack several small subjects into one job.
# Snakemake sizes the group job from the subject's DAG: the cores and memory of the jobs that
# run side by side and the runtimes summed layer by layer, with the cores capped by --cores
# (default: this submit host's cores; pass --cores N to cap one subject's job at N cores).  On
# the 2-core test node this gave: --cpus-per-task=2 --mem 6000 -t 275.
# write_provenance (not per subject) is its own small Slurm job.
group-components: [subject=1]
