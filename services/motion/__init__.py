"""The motion service: inverse kinematics, trajectories and (simulated) execution of the Panda.

Inputs:
  - query `motion/ik` (InspectionTargets -> one MotionPlan): IK for the camera poses,
    self- and scene-collision checks, and the trajectory through the reachable targets.
  - `motion/command` (MotionCommand): execute a plan (by its targets' request_id), move to
    a named start pose or explicit joints, stop, pause, resume.
Outputs:
  - `motion/plan` (MotionPlan): every plan the query returns.
  - `motion/result` (MotionResult): the outcome of each command.
  - `robot/joint_state` (JointState): 100 Hz while moving, 10 Hz while idle.
  - `error` (ErrorReport): malformed commands and failed queries.
"""
