"""Synthetic surgeries: anatomy, endoscope-like rendering and bag/case generation."""
