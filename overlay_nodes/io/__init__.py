"""Recorded data in and out: rosbag2 bags, their replay, video files, calibration files."""
