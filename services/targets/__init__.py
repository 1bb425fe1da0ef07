"""Targets: the thesis' Algorithm 2, from surface profiles to the poses the arm visits.

Inputs:  `profiler/profiles` (Profiles): ordered profile points with outward normals.
Outputs: `targets/targets` (InspectionTargets): camera and TCP poses (N x 7, world frame,
         x y z qx qy qz qw), their surface points, normals and profile ids, the parameters
         used, `path_length_m`, timings; iterations > 0 of one `session_id` (auto mode)
         are stitched onto that session's accumulated path, which is what is published.
         `error` (ErrorReport): profiles that cannot become targets (empty, NaN, zero normals).

The algorithm lives in plain functions: `generate` (camera/TCP poses, the whole plan),
`filters` (anomaly vote, trim, close targets, coord_skip), `ordering` (serpentine order,
path length, auto-mode stitching), `views` (`pipeline.strategy = "views"`: the fewest
views that inspect the profiled surface, toured) and `paths` (saved path files).
"""
