# Stage 6: pose the volume along each animation's joint-angle keyframes and render the frames.


rule render_animation:
    input:
        base=base_scan,
        weights=rules.compute_weights.output.weights,
        skeleton=rules.fit_joints.output.skeleton,
        animation=lambda wildcards: animations()[wildcards.animation],
    output:
        frames=directory(f"{RESULTS}/{{subject}}/animation/{{animation}}"),
        movie=f"{RESULTS}/{{subject}}/animation/{{animation}}.gif",
    params:
        deform={k: config["deform"][k] for k in ("blend", "method")},  # what render_animation uses
        render=config["render"],
    log:
        f"{RESULTS}/{{subject}}/logs/render_animation-{{animation}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/{{subject}}/render_animation-{{animation}}.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    group:
        "subject"
    conda:
        "../envs/volpipe.yaml"
    script:
        "../scripts/render_animation.py"
