"""regrace-slam: LiDAR SLAM back-end built around REGRACE graph-based re-localization."""

__version__ = "0.1.0"
