# Stage 4: per-voxel skinning weights on the base-pose grid (bone voxels one-hot).


rule compute_weights:
    input:
        base=base_scan,
        labels=rules.segment_bones.output.labels,
        bones=rules.describe_bones.output.bones,
        skeleton=skeleton_file,
        joints=rules.fit_joints.output.skeleton,
        landmarks=optional_input("landmarks"),
    output:
        weights=directory(f"{RESULTS}/{{subject}}/weights.zarr"),
    params:
        options=config["weights"],
    log:
        f"{RESULTS}/{{subject}}/logs/compute_weights.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/compute_weights.tsv"
    threads: 2
    resources:
        mem_mb=6000,
        runtime=30,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/compute_weights.py"
