"""rosbag2 MCAP bags: reading and writing (rosbags + mcap), synthetic bags with ground truth, replay."""
