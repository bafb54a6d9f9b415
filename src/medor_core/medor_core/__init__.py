"""Shared pure-Python library of the MEDOR graph: typed data classes, numpy to message codecs, pinhole camera model, task metrics."""
