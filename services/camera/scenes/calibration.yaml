description: >-
  Hand-eye calibration: a ChArUco board (7 x 5 squares of 30 mm, 22 mm 5X5 markers, in a
  15 mm white margin) lying on a table in front of the robot, in view from down_med.
  `surfpath calibrate hand-eye` poses the camera around it.
objects:
  - name: board
    primitive: charuco
    squares: [7, 5]
    square_m: 0.03
    marker_m: 0.022
    dictionary: 5X5_100
    pose: [0.45, 0.0, 0.1001, 0, 0, 0]
  - name: table
    role: ground
    primitive: box
    size: [0.4, 0.5, 0.1]
    pose: [0.45, 0.0, 0.05, 0, 0, 0]
ground: true
start_pose: down_med
