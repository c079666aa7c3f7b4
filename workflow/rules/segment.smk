# Stage 1: bone label map of the base pose, then per-bone surfaces, representative volumes and OBBs.


rule segment_bones:
    input:
        base=base_scan,
        skeleton=skeleton_file,
        seeds=optional_input("seeds"),
        bone_labels=optional_input("bone_labels"),
    output:
        labels=f"{RESULTS}/{{subject}}/segmentation/labels.nii.gz",
    params:
        method=config["segmentation"]["method"],
    log:
        f"{RESULTS}/{{subject}}/logs/segment_bones.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/segment_bones.tsv"
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/segment_bones.py"


rule describe_bones:
    input:
        base=base_scan,
        labels=rules.segment_bones.output.labels,
        skeleton=skeleton_file,
    output:
        bones=directory(f"{RESULTS}/{{subject}}/bones"),
    log:
        f"{RESULTS}/{{subject}}/logs/describe_bones.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/describe_bones.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/describe_bones.py"
