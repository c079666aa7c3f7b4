# A short version of config/animations/fist.yaml for the end-to-end test (5 frames).
# Angles are degrees relative to the base pose in the fitted joint frames: flexion is positive in
# the direction the fingers flexed in the phantom's poses (volpipe.joints.fit_joints), so these
# stay inside the fitted limits (observed range +- margin).
name: fist-short
frames: 5
interpolation: spline
keyframes:
  - t: 0.0
    angles: {}
  - t: 0.5
    angles:
      index_mcp: {flexion: 70}
      index_pip: {flexion: 75}
      index_dip: {flexion: 45}
      middle_mcp: {flexion: 70}
      middle_pip: {flexion: 75}
      middle_dip: {flexion: 45}
      ring_mcp: {flexion: 70}
      ring_pip: {flexion: 75}
      ring_dip: {flexion: 45}
  - t: 1.0
    angles: {}
# A dorsal-lateral view from the index side (the phantom's hand lies roughly in the LPS x-y
# plane with its back towards +z and its fingers towards +y).
camera:
  base_direction: [-1.0, 0.0, 0.8]
  view_up: [0.0, 1.0, 0.0]
  projection: perspective
  fov_deg: 30
  zoom: 1.4
transfer: mri-skin
