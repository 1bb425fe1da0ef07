"""The viewer: surfpath in Rerun, live from the bus or from an MCAP recording.

Inputs: every key under the prefix (live mode), or an MCAP file (`surfpath view FILE`).
Outputs: a Rerun recording (spawned viewer, `--connect`, `--serve`, or `--save OUT.rrd`);
nothing on the bus.
"""
