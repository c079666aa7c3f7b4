# QC figures for the report (`volpipe report` = `snakemake --report`): one figure per stage.


rule plot_segmentation:
    input:
        base=base_scan,
        labels=rules.segment_bones.output.labels,
        skeleton=skeleton_file,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/segmentation.png", category="{subject}",
                      subcategory="1 segmentation", caption="../report/segmentation.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_segmentation.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_segmentation.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_segmentation.py"


rule plot_registration:
    input:
        base=base_scan,
        scan=pose_scan,
        labels=rules.segment_bones.output.labels,
        skeleton=skeleton_file,
        registration=rules.register_pose.output.registration,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/registration-{{pose}}.png", category="{subject}",
                      subcategory="2 registration", caption="../report/registration.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_registration-{{pose}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_registration-{{pose}}.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_registration.py"


rule plot_skeleton:
    input:
        base=base_scan,
        skeleton=rules.fit_joints.output.skeleton,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/skeleton.png", category="{subject}",
                      subcategory="3 joints", caption="../report/skeleton.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_skeleton.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_skeleton.tsv"
    threads: 2
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_skeleton.py"


rule plot_weights:
    input:
        base=base_scan,
        weights=rules.compute_weights.output.weights,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/weights.png", category="{subject}",
                      subcategory="4 weights", caption="../report/weights.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_weights.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_weights.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_weights.py"


rule plot_reposed:
    input:
        image=rules.repose_scan.output.image,
        valid=rules.repose_scan.output.valid,
        scan=pose_scan,
        figures=rules.repose_scan.output.figures,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/reposed-{{pose}}.png", category="{subject}",
                      subcategory="5 volume SSD", caption="../report/reposed.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_reposed-{{pose}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_reposed-{{pose}}.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_reposed.py"


rule plot_leave_one_out:
    input:
        figures=rules.leave_one_out.output.figures,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/leave-one-out.png", category="{subject}",
                      subcategory="5 volume SSD", caption="../report/leave_one_out_chart.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_leave_one_out.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_leave_one_out.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_leave_one_out.py"


rule plot_animation:
    input:
        frames=rules.render_animation.output.frames,
    output:
        figure=report(f"{RESULTS}/{{subject}}/qc/animation-{{animation}}.png", category="{subject}",
                      subcategory="6 animations", caption="../report/animation.rst"),
    log:
        f"{RESULTS}/{{subject}}/logs/plot_animation-{{animation}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/plot_animation-{{animation}}.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=5,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/plot_animation.py"
