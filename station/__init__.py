"""The laptop side: inspect, download, ground truth, odometry, evaluation, report."""
