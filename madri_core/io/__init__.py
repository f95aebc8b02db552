"""Readers and writers of the recording formats: MP4 video (PyAV), ROS bags (rosbags), sidecars."""
