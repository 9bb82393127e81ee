"""MCAP bags in the rosbag2 layout: writing, recording, replay, info and report."""
