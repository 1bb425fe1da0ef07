description: >-
  A stepped block (0.24 m along x, 0.18 m wide, three 4 cm steps rising away from the
  robot) on the floor. Hard: sharp edges every 8 cm, across which normals must not be
  averaged; vertical risers seen from above at grazing incidence; profiles (multi-y)
  that run across every step.
objects:
  - name: stepped_block
    primitive: stepped_block
    size: [0.24, 0.18, 0.12]
    steps: 3
    pose: [0.42, 0.0, 0.0, 0, 0, 0]
ground: true
start_pose: down_med
mode: multi-y
