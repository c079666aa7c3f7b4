# Stage 2: rigid registration of every bone from the base pose to each pose (SSD over the bone).


rule register_pose:
    input:
        base=base_scan,
        scan=pose_scan,
        labels=rules.segment_bones.output.labels,
        bones=rules.describe_bones.output.bones,
        skeleton=skeleton_file,
    output:
        registration=f"{RESULTS}/{{subject}}/registration/{{pose}}.json",
    params:
        base_pose=lambda wildcards: SUBJECTS[wildcards.subject].base_pose,
        pose=lambda wildcards: wildcards.pose,
        options=config["registration"],
    log:
        f"{RESULTS}/{{subject}}/logs/register_pose-{{pose}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/register_pose-{{pose}}.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=30,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/register_pose.py"
