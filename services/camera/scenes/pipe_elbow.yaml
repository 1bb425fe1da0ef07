description: >-
  A 90 deg pipe elbow (tube radius 0.05 m, bend radius 0.15 m, 8 cm straight at each end)
  lying on the floor in front of the robot. Hard: doubly curved, with a saddle on the
  inside of the bend, steep flanks down to the floor, and profiles that cross the tube
  where it turns.
objects:
  - name: elbow
    primitive: pipe_elbow
    radius: 0.05
    bend_radius: 0.15
    angle_deg: 90
    straight: 0.08
    pose: [0.40, -0.035, 0.055, 0, 0, 0]
ground: true
start_pose: down_med
mode: multi-x
