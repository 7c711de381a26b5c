"""Accuracy and latency evaluation of registration results."""
