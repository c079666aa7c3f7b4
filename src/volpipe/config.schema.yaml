$schema: "https://json-schema.org/draft/2020-12/schema"
description: volpipe configuration (config/config.yaml). Paths are relative to the working directory or absolute.
type: object
additionalProperties: false
required: [subjects]
properties:
  results:
    type: string
    default: results
    description: output root; each subject's results go under <results>/<subject>/
  subjects:
    type: object
    minProperties: 1
    description: subjects by id
    propertyNames:
      pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
    additionalProperties:
      type: object
      if: {required: [phantom]}
      then:
          description: a synthetic phantom subject, expanded by the make_phantom rule
          additionalProperties: false
          properties:
            phantom:
              type: object
              additionalProperties: false
              properties:
                preset: {type: string, enum: [small, paper], default: small}
                seed: {type: integer, minimum: 0, default: 0}
                poses: {type: integer, minimum: 2, maximum: 20, default: 5}
                voxel_scale:
                  type: number
                  minimum: 0.5
                  maximum: 2
                  default: 1
                  description: voxel edges this many times the preset's (0.78, 0.78, 1.0) mm over the same field of view and hand (1.25 gives about half the voxels)
                snr:
                  type: [number, "null"]
                  exclusiveMinimum: 0
                  default: 20
                  description: mean noise-free soft-tissue signal of the base pose over the standard deviation of the (Rician) noise; null for noise-free scans
                bias:
                  type: number
                  minimum: 0
                  exclusiveMaximum: 1
                  default: 0.15
                  description: half range of the smooth multiplicative bias field of each scan (0.15 is +-15 %); 0 for none
      else:
          description: a scanned subject
          additionalProperties: false
          required: [poses, base_pose, skeleton]
          properties:
            poses:
              type: object
              minProperties: 2
              propertyNames:
                pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
              additionalProperties: {type: string}
              description: pose id -> path to the scan (NIfTI, NRRD, MHA)
            base_pose: {type: string, description: the pose that is segmented and animated}
            skeleton: {type: string, description: "skeleton YAML: bones [{name, label, parent}]"}
            bone_labels: {type: string, description: optional label map of the base pose (3D Slicer / ITK-SNAP)}
            landmarks: {type: string, description: optional skin landmarks (.mrk.json, LPS) for the model alignment}
            seeds: {type: string, description: optional segmentation seeds (.mrk.json; labels = bone names or background)}
            truth: {type: string, description: optional folder of ground truth in the phantom's layout (for evaluation only)}
  segmentation:
    type: object
    additionalProperties: false
    default: {}
    properties:
      method: {type: string, enum: [graphcut, threshold], default: graphcut}
  registration:
    type: object
    additionalProperties: false
    default: {}
    properties:
      dilate_mm: {type: number, minimum: 0, default: 2.5}
      sampling: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.5}
      seed: {type: integer, minimum: 0, default: 20070101}
      optimizer: {type: string, enum: [lbfgs2, gradient], default: lbfgs2}
      threads: {type: integer, minimum: 1, default: 1, description: ITK threads per registration (pinned for reproducibility)}
  joints:
    type: object
    additionalProperties: false
    default: {}
    properties:
      margin_deg: {type: number, minimum: 0, default: 30}
  weights:
    type: object
    additionalProperties: false
    default: {}
    properties:
      method: {type: string, enum: [harmonic, rbf], default: harmonic}
      max_influences: {type: integer, minimum: 1, maximum: 8, default: 4}
      contacts:
        type: string
        enum: [separate, attached]
        default: separate
        description: "separate: the soft tissue of two bones that share no joint is not attached where it touches (adducted fingers pressed together): no weight diffuses across that contact, and a finger's flesh does not follow the finger beside it; attached: the body is one block of tissue, weights diffuse across every contact"
      chunk: {type: integer, minimum: 16, default: 64}
      sharpness:
        oneOf:
          - {type: string, enum: [auto]}
          - {type: number, minimum: 1}
        default: auto
        description: "power the soft-tissue weights are raised to (then renormalised; bone voxels stay one-hot): auto picks it from 1, 1.5, 2, 3, 4, 6 and 8 (and on by 12, 16 and 24 up to 32 while the largest power tried scores best) by how well the base scan reposed with each agrees with the subject's other scanned poses (mean smoothed NCC); 1 keeps the weights as computed"
  deform:
    type: object
    additionalProperties: false
    default: {}
    properties:
      blend: {type: string, enum: [linear, dq], default: linear}
      method:
        type: string
        enum: [scan, fixed-point]
        default: scan
        description: "how the volume SSD (either engine, and the animations) finds the pre-images: scan (scan conversion of the forward-mapped rest grid, polished by the chord iteration where the blend bends; the fast default) or fixed-point (the fixed point over coarse output cells)"
      engine:
        type: string
        enum: [memory, chunked]
        default: memory
        description: "repose_scan's volume SSD: memory (deform_volume, numba in memory) or chunked (deform_chunked: zarr in, dask blocks of chunks^3 output voxels, by either method; the memory engine's result, with method fixed-point when chunks is 64, its warm-start segment)"
      chunks:
        type: integer
        minimum: 8
        multipleOf: 4
        description: "edge (voxels) of the chunked engine's blocks (its output chunks); by default 128 with method scan (the ring of cells that each block converts again is a smaller share of a larger block) and 64 with method fixed-point (its warm-start segment, the memory engine's); ignored by the memory engine"
      scheduler:
        type: string
        minLength: 1
        description: "address of a dask distributed scheduler (e.g. tcp://host:8786) whose workers run the chunked engine's blocks; only meaningful with engine: chunked (ignored, with a warning, by the memory engine); never changes results, so changing it reruns nothing"
  render:
    type: object
    additionalProperties: false
    default: {}
    properties:
      size: {type: array, items: {type: integer, minimum: 16}, minItems: 2, maxItems: 2, default: [256, 256]}
      transfer: {type: string, default: mri-skin}
      mode: {type: string, enum: [composite, mip], default: composite}
      fps: {type: number, exclusiveMinimum: 0, default: 12}
      mp4: {type: boolean, default: false}
      out_of_limits:
        type: string
        enum: [clamp, error]
        default: clamp
        description: an animation angle outside the fitted joint limits is clamped (with a warning in the log) or is an error
  animations:
    type: object
    default: {}
    description: animation name -> path to a joint-angle keyframe YAML, rendered for every subject
    propertyNames:
      pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
    additionalProperties: {type: string}
