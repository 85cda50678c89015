"""Analyses of the closed loop that run the real controller and plant code (no separate model to keep in step)."""
