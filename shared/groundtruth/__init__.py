"""Ground truth from an overhead camera: the per-frame code both sides run.

The station runs it on recorded sessions and videos; the robot daemon runs the
same code live on each record. Calibration, tracking and reports that only the
station needs live in ``station.groundtruth``.
"""
