"""Live monitoring: a shippable bundle (bundle.py), calibrated alarms (calibrate.py), the streaming
monitor (monitor.py) and replaying recordings through it (replay.py)."""
