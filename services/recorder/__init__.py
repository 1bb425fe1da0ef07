"""The recorder: every surfpath stream into MCAP files, plus replay and JSON export.

Inputs: every key under the prefix (`recorder.keys`, default `**`): commands and results
on reliable, never-dropping subscriptions; camera frames on a bounded stream queue whose
drops are counted. Outputs: MCAP files in `recorder.directory`; write errors and keys
without a message type on `error`.
"""
