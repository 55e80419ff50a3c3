"""``station bridge``: the robot live in Foxglove (a Foxglove WebSocket server, foxglove-sdk)."""
