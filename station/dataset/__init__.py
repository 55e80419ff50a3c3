"""``station dataset``: sessions as one Parquet data set (see ``write``)."""

FORMAT = "odomlab-parquet-1"
INDEX = "dataset.json"  # in the data set's folder: its sessions, written last
TABLES = ("records", "encoders", "imu", "scans", "poses")
