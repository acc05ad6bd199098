"""The `rideblend` CLI: one module per subcommand (``hil`` and ``bench`` are packages), and what
they share (``cli``, ``options``, ``plotting``). What they compute comes from ``rideblend_analysis``."""
