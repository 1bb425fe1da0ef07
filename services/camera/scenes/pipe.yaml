description: >-
  A pipe (radius 0.07 m, 0.40 m long, axis along y) lying in a cradle in front of the
  robot. Hard: its section turns the normal through 90 deg within 11 cm, so a fixed
  normal neighbourhood averages across the curvature; from above, its flanks are seen at
  grazing incidence, where the depth noise grows fastest, and its lower half not at all.
objects:
  - name: pipe
    primitive: cylinder
    radius: 0.07
    height: 0.40
    pose: [0.42, 0.0, 0.12, 90, 0, 0]
  - name: cradle
    role: ground
    primitive: box
    size: [0.06, 0.30, 0.05]
    pose: [0.42, 0.0, 0.025, 0, 0, 0]
ground: true
start_pose: down_med
mode: multi-y
