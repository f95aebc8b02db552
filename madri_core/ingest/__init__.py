"""Ingestion: clips from video, sensor windows from ROS bags, scene-graph matrices, the clip table."""
