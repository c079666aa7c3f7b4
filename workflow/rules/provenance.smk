# The provenance file: resolved config and software versions, beside the results.


rule write_provenance:
    output:
        provenance=f"{RESULTS}/provenance.json",
    params:
        config=lambda wildcards: json.dumps(config, sort_keys=True, default=str),
    log:
        f"{RESULTS}/logs/provenance.log",
    benchmark:
        f"{RESULTS}/benchmarks/provenance.tsv"
    threads: 1
    resources:
        mem_mb=256,
        runtime=5,
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/write_provenance.py"
