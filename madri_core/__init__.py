"""MADRI: multimodal anomaly detection in human-robot interaction by feature reconstruction."""
__version__ = "0.5.0"
