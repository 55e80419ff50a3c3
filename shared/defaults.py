"""Numbers the robot and the station must agree on, defined once.

The station sends drive commands at ``COMMAND_HZ`` (teleop, scripted runs,
the console, the bridge), and the robot's own autopilot and the offline
simulation send them at the same rate, so a simulated session sees the same
command stream as a driven one. The ports are the defaults of both configs.
"""

from __future__ import annotations

#: Drive commands per second, wherever they come from.
COMMAND_HZ = 20.0
COMMAND_PERIOD_S = 1.0 / COMMAND_HZ
COMMAND_PERIOD_NS = round(1e9 / COMMAND_HZ)

#: robotd's request (ROUTER) and telemetry (PUB) ports, and the port offering its public key.
CONTROL_PORT = 7711
TELEMETRY_PORT = 7712
KEY_PORT = 7713

#: The robot stops its motors this long after the last drive command (``drive.deadman_s``).
DEADMAN_S = 0.5

#: ZMTP heartbeats on the control link, both ends: one every HEARTBEAT_S, and the link
#: counts as dead after HEARTBEAT_MISSES of them go unanswered.
HEARTBEAT_S = 1.0
HEARTBEAT_MISSES = 3
