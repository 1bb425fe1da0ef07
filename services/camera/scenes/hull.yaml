description: >-
  An elongated hull-like body: an ellipsoid 0.68 m long along y, 0.18 m wide and 0.14 m
  high, resting on the floor in front of the robot. Hard: longer than the first view
  sees well, its ends curving away at grazing incidence, and its flanks steepening to
  vertical at the floor.
objects:
  - name: hull
    primitive: ellipsoid
    semi_axes: [0.09, 0.34, 0.07]
    pose: [0.45, 0.0, 0.07, 0, 0, 0]
ground: true
start_pose: down_med
mode: multi-y
