# Stage 5: volume SSD of the base scan with each pose's registered bone transforms, compared with
# the scan of that pose (the direct check of the whole method against a real scan).


rule repose_scan:
    input:
        base=base_scan,
        scan=pose_scan,
        labels=rules.segment_bones.output.labels,
        weights=rules.compute_weights.output.weights,
        registration=rules.register_pose.output.registration,
        skeleton=rules.fit_joints.output.skeleton,
        true_labels=truth_file("labels-{pose}.nii.gz"),
    output:
        image=f"{RESULTS}/{{subject}}/reposed/{{pose}}.nii.gz",
        figures=f"{RESULTS}/{{subject}}/reposed/{{pose}}.json",
    params:
        options=config["deform"],
    log:
        f"{RESULTS}/{{subject}}/logs/repose_scan-{{pose}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/repose_scan-{{pose}}.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=20,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/repose_scan.py"
