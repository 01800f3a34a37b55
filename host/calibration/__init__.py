"""Calibration math (pure: no I/O). See docs/CONVENTIONS.md for frames, angles and pixels."""
