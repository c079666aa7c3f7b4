# Spread the fingers apart and back (MCP abduction of the index and ring fingers, +-15 degrees).
# In the fitted MCP frames, abduction is about a = t x f (t: towards the finger, f: the flexion
# axis); with flexion positive towards the palm a positive abduction moves the index finger away
# from the middle one and a negative one moves the ring finger away.
name: spread
fps: 12
duration: 2.0
interpolation: spline
keyframes:
  - t: 0.0
    angles: {}
  - t: 0.5
    angles:
      index_mcp: {abduction: 15}
      middle_mcp: {abduction: 0}
      ring_mcp: {abduction: -15}
  - t: 1.0
    angles: {}
# Looking at the back of the hand (roughly +z in the phantom), fingers up.
camera:
  base_direction: [0.0, 0.0, 1.0]
  view_up: [0.0, 1.0, 0.0]
  projection: orthographic
  zoom: 1.4
transfer: mri-skin
