"""Plant configuration: ``plant.toml`` into frozen dataclasses, validated at load.

Sections ``[sim]`` (discretisation and run), ``[inverter]`` (the four Elaphe L1500 inverters) and
``[sensor]`` (body IMU, speed source); the half-car itself comes from ``vehicle.toml``
(:mod:`plant_sim.vehicle`). Read with the contract's one reader (:mod:`rideblend_dbc.config`): every
field carries its bound, the simulated motor's ratings default to the hardware the DBC drives
(:mod:`rideblend_dbc.hardware`), and an error names the file, the key, the value and the bound.
A key missing from the file takes the default written here (the shipped ``plant.toml`` lists them,
with why); the frame periods default to the DBC's cycle times and the motor's ratings to the
hardware's, so the shipped file does not repeat them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from plant_sim.vehicle import PITCH_MOMENTS, VehicleParams, load_vehicle_params
from rideblend_dbc.codec import default_codec
from rideblend_dbc.config import ConfigError, choice, fail, from_table, integer, load_toml, number
from rideblend_dbc.e2e import MAX_COUNTER_JUMP
from rideblend_dbc.hardware import motor
from rideblend_dbc.timing import CONTROL_PERIOD_MS_MAX, CONTROL_PERIOD_MS_MIN

DEFAULT_CONFIG_PATH = Path(__file__).with_name("plant.toml")

#: Body models of the simulator.
MODELS = ("rigid", "unsprung")


class PlantConfigError(ConfigError):
    """A plant parameter is missing, of the wrong type or out of bounds (names file, parameter, value, bound)."""


def _dbc(signal: str, end: str):
    """A bound read from the DBC: the ``"minimum"`` or ``"maximum"`` that ``signal`` can carry."""
    return lambda _values: getattr(default_codec().signal(signal), end)


def _dbc_cycle_ms(message: str):
    """A default read from the DBC: the cycle time of ``message`` (GenMsgCycleTime), ms."""
    return lambda: float(default_codec().cycle_ms[message])


@dataclass(frozen=True)
class SimConfig:
    """Discretization and run parameters."""

    period_ms: float = field(default=2.0, metadata=number(CONTROL_PERIOD_MS_MIN, CONTROL_PERIOD_MS_MAX))
    substeps: int = field(default=4, metadata=integer(1, 64))
    model: str = field(default="rigid", metadata=choice(MODELS))
    pitch_moment: str = field(default="physical", metadata=choice(PITCH_MOMENTS))
    speed_mps: float = field(default=30.0, metadata=number(0.0, _dbc("ESC_VehSpeed_Speed", "maximum"), lo_open=True,
                                                           why="the range of ESC_VehSpeed_Speed"))
    chunk_periods: int = field(default=2500, metadata=integer(10, 1_000_000))
    #: mass for the reported speed change from a net longitudinal force; None: the vehicle's total
    #: (:attr:`plant_sim.vehicle.VehicleParams.total_mass_kg`)
    vehicle_mass_kg: float | None = field(default=None, metadata=number(0.0, 1e5, lo_open=True))
    road_band_hz: float = field(default=200.0, metadata=number(1.0, 1e5))

    @property
    def period_s(self) -> float:
        return self.period_ms * 1e-3

    @property
    def period_ns(self) -> int:
        return int(round(self.period_ms * 1e6))

    @property
    def substep_s(self) -> float:
        return self.period_s / self.substeps


@dataclass(frozen=True)
class InverterConfig:
    """One L1500 inverter (all four share it). Torques per motor."""

    request_timeout_ms: float = field(default=10.0, metadata=number(0.0, 10000.0, lo_open=True))
    ramp_down_nm_per_s: float = field(default=50000.0, metadata=number(0.0, 1e7, lo_open=True))
    rate_limit_nm_per_s: float = field(default=200000.0, metadata=number(0.0, 1e8, lo_open=True))
    torque_tau_ms: float = field(default=2.0, metadata=number(0.0, 1000.0))
    peak_torque_nm: float = field(default_factory=lambda: motor().peak_torque_nm,
                                  metadata=number(0.0, _dbc("RB_TorqueReq_F_Left", "maximum"), lo_open=True,
                                                  why="the range of the torque requests"))
    continuous_torque_nm: float = field(default_factory=lambda: motor().continuous_torque_nm,
                                        metadata=number(0.0, lambda v: v["peak_torque_nm"], lo_open=True,
                                                        why="<= inverter.peak_torque_nm"))
    max_counter_delta: int = field(default=3, metadata=integer(1, MAX_COUNTER_JUMP))
    status_period_ms: float = field(default_factory=_dbc_cycle_ms("INV_FL_Status"), metadata=number(1.0, 1000.0))
    ambient_degc: float = field(default=40.0, metadata=number(_dbc("INV_FL_Status_Temp", "minimum"), 80.0))
    derate_start_degc: float = field(default=120.0, metadata=number(lambda v: v["ambient_degc"], 200.0, lo_open=True))
    derate_full_degc: float = field(default=150.0, metadata=number(lambda v: v["derate_start_degc"], 210.0,
                                                                   lo_open=True))
    overtemp_fault_degc: float = field(default=170.0, metadata=number(lambda v: v["derate_full_degc"],
                                                                      _dbc("INV_FL_Status_Temp", "maximum"),
                                                                      lo_open=True))
    peak_duration_s: float = field(default=30.0, metadata=number(0.0, 3600.0, lo_open=True))

    @property
    def rise_at_continuous_k(self) -> float:
        """Steady winding temperature rise at the continuous torque, K (lands on derate_full)."""
        return self.derate_full_degc - self.ambient_degc

    @property
    def thermal_tau_s(self) -> float:
        """Winding time constant chosen so peak torque from ambient reaches derate_start in peak_duration_s."""
        rise_peak = self.rise_at_continuous_k * (self.peak_torque_nm / self.continuous_torque_nm) ** 2
        frac = (self.derate_start_degc - self.ambient_degc) / rise_peak
        if frac >= 1.0:  # peak torque would never reach derate_start: no finite tau fits
            raise PlantConfigError("inverter.peak_duration_s", self.peak_duration_s,
                                   "reachable: peak torque must heat past derate_start_degc")
        return -self.peak_duration_s / math.log1p(-frac)

    def torque_avail_nm(self, temp_degc: float) -> float:
        """Thermal torque limit (TqAvail) at a winding temperature, N m: peak up to derate_start,
        then linear down to the continuous torque at derate_full."""
        if temp_degc <= self.derate_start_degc:
            return self.peak_torque_nm
        if temp_degc >= self.derate_full_degc:
            return self.continuous_torque_nm
        frac = (temp_degc - self.derate_start_degc) / (self.derate_full_degc - self.derate_start_degc)
        return self.peak_torque_nm + frac * (self.continuous_torque_nm - self.peak_torque_nm)


@dataclass(frozen=True)
class SensorConfig:
    """Body IMU and speed source."""

    imu_noise_mps2: float = field(default=0.02, metadata=number(0.0, 10.0))
    pitch_rate_noise_radps: float = field(default=0.001, metadata=number(0.0, 1.0))
    aa_cutoff_hz: float = field(default=100.0, metadata=number(1.0, 5000.0))
    aa_order: int = field(default=2, metadata=integer(2, 2))
    speed_period_ms: float = field(default_factory=_dbc_cycle_ms("ESC_VehSpeed"), metadata=number(1.0, 1000.0))


@dataclass(frozen=True)
class PlantConfig:
    """The plant simulator's configuration: ``plant.toml``'s sections and the vehicle's parameters."""

    sim: SimConfig
    inverter: InverterConfig
    sensor: SensorConfig
    vehicle: VehicleParams


#: The bound of every vehicle speed the plant takes (``[sim] speed_mps``), for ``rideblend_dbc.config.check``.
SPEED_CHECK = next(f for f in fields(SimConfig) if f.name == "speed_mps").metadata

_SECTIONS = {"sim": SimConfig, "inverter": InverterConfig, "sensor": SensorConfig}


def load_plant_config(path: str | Path | None = None, vehicle: VehicleParams | None = None, **overrides: Any) -> PlantConfig:
    """Load and validate plant.toml (default: the packaged one).

    ``overrides`` are ``section__name=value`` (e.g. ``sim__model="unsprung"``) and win over the file.
    :raises PlantConfigError: unknown section or parameter, bad type or value.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    data = load_toml(path, PlantConfigError)
    for key in data:
        if key not in _SECTIONS:
            fail(PlantConfigError, f"[{key}]", data[key], f"a known section ({', '.join(_SECTIONS)})", path)
    for key, value in overrides.items():
        sec, _, name = key.partition("__")
        if sec not in _SECTIONS or not name:
            fail(PlantConfigError, key, value, "section__name of a known section")
        data.setdefault(sec, {})[name] = value
    try:
        built = {sec: from_table(cls, data.get(sec, {}), section=sec, file=path, error=PlantConfigError)
                 for sec, cls in _SECTIONS.items()}
    except PlantConfigError as exc:
        if exc.key is not None and exc.key.replace(".", "__", 1) in overrides:
            # the value came from the caller (a flag), not from the file: do not blame the file
            raise PlantConfigError(exc.key, exc.value, exc.bound) from None
        raise
    cfg = PlantConfig(vehicle=vehicle or load_vehicle_params(), **built)
    # the IMU anti-alias filter must be well resolved by the substeps it is discretised on
    half_nyquist = 0.25 / cfg.sim.substep_s
    if cfg.sensor.aa_cutoff_hz >= half_nyquist:
        fail(PlantConfigError, "sensor.aa_cutoff_hz", cfg.sensor.aa_cutoff_hz,
             f"< substep Nyquist/2 = {half_nyquist:g} Hz", path)
    return cfg
