# Stage 3: joint centres and axes by least squares over the poses -> the kinematic skeleton.


rule fit_joints:
    input:
        registrations=registration_files,
        bones=rules.describe_bones.output.bones,
        labels=rules.segment_bones.output.labels,
        skeleton=skeleton_file,
    output:
        skeleton=f"{RESULTS}/{{subject}}/skeleton.json",
    params:
        base_pose=lambda wildcards: SUBJECTS[wildcards.subject].base_pose,
        options=config["joints"],
    log:
        f"{RESULTS}/{{subject}}/logs/fit_joints.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/fit_joints.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/fit_joints.py"
