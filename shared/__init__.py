"""What the robot daemon and the station both need: record format, sessions, survey."""

__version__ = "0.1.0"
