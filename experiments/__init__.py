"""Experiment and benchmark entry points (``python -m experiments.<name>``)."""
