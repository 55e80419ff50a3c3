"""SLAM on LiDAR scans: pose-graph SLAM with loop closures, a Rao-Blackwellized filter."""
