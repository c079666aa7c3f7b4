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


# Leave-one-pose-out validation: each pose reached by joint angles from the joints fitted without
# it (and weights calibrated without it), compared with its scan; for subjects with at least two
# poses besides the base (with one, no other pose is left to fit the joints from).
rule leave_one_out:
    input:
        base=base_scan,
        scans=lambda wildcards: list(SUBJECTS[wildcards.subject].poses.values()),
        registrations=registration_files,
        labels=rules.segment_bones.output.labels,
        bones=rules.describe_bones.output.bones,
        skeleton=skeleton_file,
        surface=rules.align_model.output.surface,
        true_labels=lambda wildcards: [
            f"{SUBJECTS[wildcards.subject].truth}/labels-{p}.nii.gz"
            for p in SUBJECTS[wildcards.subject].other_poses
        ]
        if SUBJECTS[wildcards.subject].truth
        else [],
    output:
        figures=report(f"{RESULTS}/{{subject}}/validation/leave-one-out.json", category="{subject}",
                       subcategory="5 volume SSD", caption="../report/leave_one_out.rst"),
    params:
        base_pose=lambda wildcards: SUBJECTS[wildcards.subject].base_pose,
        weights_options=config["weights"],
        joint_options=config["joints"],
        options={"blend": config["deform"]["blend"], "method": config["deform"]["method"]},
    log:
        f"{RESULTS}/{{subject}}/logs/leave_one_out.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/leave_one_out.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/leave_one_out.py"
