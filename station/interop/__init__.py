"""Out of the house and back: ROS 2 bags, CSV, KITTI/TUM, and ROS bags in.

Everything here speaks standard ROS messages (rosbags' typestore, ROS 2
Humble definitions) in the REP 103 units and axes and the REP 105 frames
``map`` (the arena's floor frame: the ground truth's), ``odom`` (where every
odometry method starts), ``base_link`` (the robot: x forward, y left, z up),
``laser`` and ``camera``.
"""
