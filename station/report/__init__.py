"""``station process``: ground truth, every odometry method, evaluation, and the report."""
