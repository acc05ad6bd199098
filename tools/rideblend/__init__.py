"""rideblend tools: the CLI, the paper analysis, HIL orchestration, log decoding, reports, benchmarks."""
