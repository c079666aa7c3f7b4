# volpipe configuration: the built-in synthetic hand phantom as the default subject.
# Every key is described in workflow/schemas/config.schema.yaml (defaults filled from there).
results: results

subjects:
  phantom:
    phantom: {preset: small, seed: 0, poses: 5}
  # A scanned subject names its files instead:
  # hand01:
  #   poses: {open: scans/hand01-open.nii.gz, fist: scans/hand01-fist.nii.gz, spread: scans/hand01-spread.nii.gz}
  #   base_pose: open
  #   skeleton: scans/hand01-skeleton.yaml
  #   seeds: scans/hand01-seeds.mrk.json        # or bone_labels: scans/hand01-labels.nii.gz
  #   landmarks: scans/hand01-landmarks.mrk.json

segmentation:
  method: graphcut

registration:
  dilate_mm: 2.5
  sampling: 0.5
  seed: 20070101
  optimizer: lbfgs2
  threads: 1

weights:
  method: harmonic
  max_influences: 4

deform:
  blend: linear

render:
  size: [256, 256]
  transfer: mri-skin
  mode: composite
  fps: 12

animations:
  fist: config/animations/fist.yaml
  spread: config/animations/spread.yaml
