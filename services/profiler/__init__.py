"""The profiler: merged cloud -> clusters -> object profiles (Alg. 1 steps 5-6).

Inputs: `sampler/cloud` (PointCloud, label "merged"); `profiler/request` (ProfileRequest,
command: mode, optional cluster ids, parameter overrides, for the newest clusters of a
request id).
Outputs: `profiler/clusters` (Clusters: the processed cloud with normals, a label per
point, per-cluster sizes/centroids/extents and the default selection), `profiler/profiles`
(Profiles: ordered points and normals with a profile id per point, axis and slice index
per profile), `debug/<stage>` (PointCloud per stage with `pipeline.debug`), `error`
(ErrorReport with the request id: empty cloud, no cluster, unknown cluster id, bad mode,
profile of fewer than two points).
"""
