"""The sampler: s consecutive camera frames -> one merged world-frame cloud (Alg. 1 steps 3-4).

Inputs: `sampler/capture` (CaptureRequest, command); frames from the query
`camera/<id>/frames` (CaptureRequest -> RgbdFrames), or, when no camera answers (an MCAP
replay), the next `samples` frames arriving on the stream `camera/<id>/frame`.
A capture of role "view" (a survey view) is answered with its voxel means and their
counts (label "survey_view") for the profiler to fuse; role "fuse" is the profiler's.
Outputs: `sampler/cloud` (PointCloud, label "merged": viewpoint and view axis of the
camera, per-sample point counts, the kept samples, time per stage), `debug/<stage>`
(PointCloud per stage with `pipeline.debug`), `error` (ErrorReport with the request id:
no frames, no valid depth, everything cropped away).
"""
