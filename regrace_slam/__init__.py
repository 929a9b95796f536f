"""regrace-slam: LiDAR SLAM back-end built around REGRACE graph-based re-localization."""

import logging

__version__ = "0.1.0"

# The library logs (e.g. why a cache entry was not reused) and leaves showing it to the application:
# ``logging.basicConfig(level=logging.INFO)`` or ``regrace-slam --verbose``.
logging.getLogger(__name__).addHandler(logging.NullHandler())
