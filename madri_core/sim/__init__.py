"""PyBullet simulation of the human-robot handover task and its failures."""
