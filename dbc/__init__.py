"""The CAN database: the single source of truth for every frame on the rideblend bus."""
from pathlib import Path

#: Path of the DBC file that defines every frame on the bus.
DBC_PATH = Path(__file__).with_name("rideblend.dbc")
