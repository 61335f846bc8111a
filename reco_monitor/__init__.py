"""reco-monitor: offline calibration monitoring for roadside cameras."""

__version__ = "0.1.0"
