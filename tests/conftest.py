"""Fixtures shared across test modules."""
from test_hil_faults import system  # noqa: F401  (bus, plant and controller processes, ACTIVE: tests/test_attacks.py)
