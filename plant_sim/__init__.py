"""Plant: half-car model, ISO 8608 roads, ISO 2631-1 comfort, L1500 inverters, sensors."""
