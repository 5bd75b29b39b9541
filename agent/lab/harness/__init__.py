"""The bench harness (`parkagent harness`): a trip's log files piped through vcan (or a
python-can bus) into the live daemon and checked against the replay, or the bus saturated
to measure what the daemon keeps up with.

- vcan.py: the rig (vcan interfaces, can-utils, a private udp_multicast bus, the VM hint)
- players.py, gps.py: the players that put frames and NMEA out at the recorded pace
- daemon.py: `parkagent run` as a child process, and the wait until it took it all in
- files.py: slicing, stretching, reading and writing trips (the trip as played)
- compare.py: live against the replay, what may differ and why, the verdict
- trip_mode.py, load_mode.py (with load_gen.py): the two runs
"""

from agent.lab.harness.compare import Report
from agent.lab.harness.load_mode import run_load
from agent.lab.harness.trip_mode import run_trip
from agent.lab.harness.vcan import HarnessEnvError, private_udp_multicast

__all__ = ["HarnessEnvError", "Report", "private_udp_multicast", "run_load", "run_trip"]
