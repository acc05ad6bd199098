"""Ride-blending controller firmware: a pure step core inside a thin I/O shell."""
