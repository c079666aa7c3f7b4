# Stage 5: volume SSD of the base scan with each pose's registered bone transforms, compared with
# the scan of that pose (the direct check of the whole method against a real scan).


# The rule's params are the deform options that can change the reposed scan: blend and method
# always, engine and chunks for the chunked engine.  The dask scheduler address is left out: it
# says where the blocks run, not what they compute, so the script reads it from the config and
# changing it reruns nothing.
DEFORM_OPTIONS = {"blend": config["deform"]["blend"], "method": config["deform"]["method"]}
if config["deform"]["engine"] == "chunked":
    DEFORM_OPTIONS.update(engine="chunked", chunks=config["deform"].get("chunks"))  # None: the method's default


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
        valid=f"{RESULTS}/{{subject}}/reposed/valid/{{pose}}.nii.gz",
        figures=f"{RESULTS}/{{subject}}/reposed/{{pose}}.json",
    params:
        options=DEFORM_OPTIONS,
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
