# Snakemake profile for a Slurm cluster (snakemake-executor-plugin-slurm >= 2.0).
#   snakemake --profile profiles/slurm [--configfile ...]
# Runtime settings only (the config holds the science).  Site settings such as the account or
# partition go in default-resources (slurm_account: ..., slurm_partition: ...) or a site profile.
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
# All jobs of one subject (group "subject" in every per-subject rule) run in one Slurm job, so a
# subject costs one queue wait instead of ~15; inside it Snakemake runs the subject's jobs in
# parallel on the allocation's cores.  subject=1: one subject per Slurm job.
group-components: [subject=1]
# Keep the cluster job's cores within a node (a subject's widest layer would ask for more).
