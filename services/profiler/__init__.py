"""The profiler: merged cloud -> clusters -> object profiles (Alg. 1 steps 5-6).

Inputs: `sampler/cloud` (PointCloud, label "merged"; label "survey_view": a survey
view's voxel means, kept for its fusion); `sampler/capture` (CaptureRequest: a capture on
the way, or role "fuse": fuse the named capture and survey views, `survey.py`, and
cluster the fused cloud under the request's id); `profiler/request` (ProfileRequest,
command: mode, optional cluster ids, parameter overrides, for the newest clusters of a
request id).
Outputs: `profiler/clusters` (Clusters: the processed cloud with normals, a label per
point, per-cluster sizes/centroids/extents and the default selection), `profiler/profiles`
(Profiles: ordered points and normals with a profile id per point, axis and slice index
per profile), `sampler/cloud` (PointCloud, label "fused": a survey's fused cloud),
`debug/<stage>` (PointCloud per stage with `pipeline.debug`), `error`
(ErrorReport with the request id: empty cloud, no cluster, unknown cluster id, bad mode,
profile of fewer than two points, a fusion of captures or views it does not hold).
"""
