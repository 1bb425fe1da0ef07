"""The camera service: a simulated eye-in-hand D435 on scene meshes, or a RealSense.

Inputs: `robot/joint_state` (JointState: the newest sets the camera pose by Panda
forward kinematics; before any, the scene's start pose).
Outputs: `camera/<id>/frame` (RgbdFrame stream at camera.fps, drops under congestion),
`camera/<id>/info` (CameraInfo, about 1 Hz), and the query `camera/<id>/frames`
(CaptureRequest -> `samples` consecutive fresh RgbdFrames).
"""
