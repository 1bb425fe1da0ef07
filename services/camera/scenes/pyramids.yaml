description: >-
  A part of three square pyramids side by side along y on a 2 cm base plate: faces at
  55, 61 and 45 deg. Hard: sharp ridges and apexes where four faces meet, steep faces
  seen from above at grazing incidence, and profiles (multi-x) that run over all three
  and down into the gaps between them.
objects:
  - name: base_plate
    primitive: box
    size: [0.16, 0.46, 0.02]
    pose: [0.42, 0.0, 0.01, 0, 0, 0]
  - name: pyramid_a
    primitive: pyramid
    base: 0.14
    height: 0.10
    pose: [0.42, -0.15, 0.02, 0, 0, 0]
  - name: pyramid_b
    primitive: pyramid
    base: 0.10
    height: 0.09
    pose: [0.42, 0.0, 0.02, 0, 0, 0]
  - name: pyramid_c
    primitive: pyramid
    base: 0.12
    height: 0.06
    pose: [0.42, 0.14, 0.02, 0, 0, 0]
ground: true
start_pose: down_med
mode: multi-x
