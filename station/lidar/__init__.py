"""2-D LiDAR: scans (sessions and CARMEN logs), ICP scan matching, occupancy grids.

Station-side only: it reads what the robot recorded (or a public log) and
never imports ``robot``.
"""
