"""conedata: cone keypoint labels, stores and releases."""

__version__ = "0.1.0"
