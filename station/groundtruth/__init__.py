"""Ground truth on the station: session calibration, tracking, outputs, the paper's method."""
