# Default Snakemake profile (runtime settings; the config holds the science).
cores: all
rerun-incomplete: true
rerun-triggers: [mtime, params, input, software-env]
printshellcmds: true
show-failed-logs: true
keep-going: false
latency-wait: 10
