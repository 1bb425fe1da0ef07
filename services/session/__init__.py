"""The session controller: runs inspections step by step over the bus.

Inputs: session/command (SessionCommand: inspect, replay, answer, cancel), and the
results of every step: sampler/cloud, profiler/clusters, profiler/profiles,
targets/targets, motion/result, error; motion/ik as a query.
Outputs: session/status (SessionStatus per step), sampler/capture, profiler/request,
motion/command.
"""
