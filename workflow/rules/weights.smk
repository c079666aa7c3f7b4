# Stage 4: the generic skinned model aligned to the scan, then per-voxel skinning weights on the
# base-pose grid (bone voxels one-hot).


rule align_model:
    input:
        base=base_scan,
        bones=rules.describe_bones.output.bones,
        skeleton=skeleton_file,
        joints=rules.fit_joints.output.skeleton,
        landmarks=optional_input("landmarks"),
    output:
        mesh=f"{RESULTS}/{{subject}}/model/aligned.ply",
        surface=f"{RESULTS}/{{subject}}/model/surface-weights.npz",
        alignment=f"{RESULTS}/{{subject}}/model/alignment.json",
    log:
        f"{RESULTS}/{{subject}}/logs/align_model.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/align_model.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=20,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/align_model.py"


rule compute_weights:
    input:
        base=base_scan,
        labels=rules.segment_bones.output.labels,
        skeleton=skeleton_file,
        surface=rules.align_model.output.surface,
        # the scanned poses and their registrations calibrate the weights' sharpness
        scans=lambda wildcards: list(SUBJECTS[wildcards.subject].poses.values()),
        registrations=registration_files,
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
