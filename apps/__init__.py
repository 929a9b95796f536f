"""The regrace-slam command line: a thin layer over the library."""
