"""Heater model: three supply output channels (1-based), each driving one ceramic heater plate.

Electrical: the plate is an ohmic load R; the channel regulates constant voltage until the load
current would exceed the current setpoint, then constant current (the usual bench-supply CV/CC
cross-over). OVP/OCP compare the output with the protection levels and latch a trip (output off).

Thermal: first-order lag, ``dT/dt = (T_eq(P) - T) / tau`` with ``T_eq = ambient + c_per_w * P``;
the power is piecewise constant between commands, so the update is the exact exponential.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.sim.config import HeaterModelConfig, HeaterTargetConfig


@dataclass
class SupplyChannel:
    channel: int
    voltage_max_v: float
    current_max_a: float
    voltage_set_v: float = 0.0
    current_set_a: float = 0.0
    ovp_v: float = 33.0
    ocp_a: float = 5.5
    output_on: bool = False
    trip: str | None = None          # None, "ovp", "ocp"
    armed_trip: str | None = None    # an injected trip waiting for the output to go on


class Plate:
    """One heater plate's temperature, rebased at every power change."""

    def __init__(self, cfg: HeaterTargetConfig, ambient_c: float):
        self.cfg = cfg
        self.ambient_c = ambient_c
        self.t_ref = 0.0
        self.temp_ref_c = ambient_c
        self.power_w = 0.0
        self.unstable = False

    def equilibrium_c(self) -> float:
        return self.ambient_c + self.cfg.c_per_w * self.power_w

    def base_temp_c(self, t: float) -> float:
        teq = self.equilibrium_c()
        return teq + (self.temp_ref_c - teq) * math.exp(-max(t - self.t_ref, 0.0) / self.cfg.tau_s)

    def set_power(self, t: float, power_w: float) -> None:
        self.temp_ref_c = self.base_temp_c(t)
        self.t_ref = t
        self.power_w = power_w

    def time_to_settle_s(self, t: float, tol_c: float) -> float:
        """Virtual seconds until the (lag-only) temperature is within tol_c of its equilibrium."""
        gap = abs(self.base_temp_c(t) - self.equilibrium_c())
        return 0.0 if gap <= tol_c else self.cfg.tau_s * math.log(gap / tol_c)


class HeaterBank:
    """The three channels and plates; target i is heated by channel i."""

    def __init__(self, cfg: HeaterModelConfig):
        self.cfg = cfg
        self.channels = {i: SupplyChannel(i, cfg.voltage_max_v, cfg.current_max_a) for i in (1, 2, 3)}
        self.plates = {i: Plate(cfg.targets[i - 1], cfg.ambient_c) for i in (1, 2, 3)}

    def output(self, ch: int) -> tuple[float, float]:
        """Measured (voltage_v, current_a) of channel ``ch`` now."""
        c = self.channels[ch]
        if not c.output_on or c.trip:
            return 0.0, 0.0
        r = self.plates[ch].cfg.resistance_ohm
        v = min(c.voltage_set_v, c.voltage_max_v)
        i_lim = min(c.current_set_a, c.current_max_a)
        if v / r <= i_lim:
            return v, v / r
        return i_lim * r, i_lim

    def apply(self, t: float, ch: int) -> None:
        """Re-evaluate protection and the plate power after a change on channel ``ch``."""
        c = self.channels[ch]
        if c.output_on and not c.trip:
            if c.armed_trip:
                c.trip, c.armed_trip = c.armed_trip, None
            else:
                v, i = self.output(ch)
                if v > c.ovp_v + 1e-9 or c.voltage_set_v > c.ovp_v + 1e-9:
                    c.trip = "ovp"
                elif i > c.ocp_a + 1e-9:
                    c.trip = "ocp"
            if c.trip:
                c.output_on = False
        v, i = self.output(ch)
        self.plates[ch].set_power(t, v * i)

    def inject_trip(self, t: float, ch: int, kind: str) -> None:
        c = self.channels[ch]
        if c.output_on:
            c.trip, c.output_on = kind, False
            self.apply(t, ch)
        else:
            c.armed_trip = kind

    def temp_c(self, t: float, target: int) -> float:
        p = self.plates[target]
        temp = p.base_temp_c(t)
        if p.unstable:
            temp += self.cfg.unstable_amplitude_c * math.sin(2 * math.pi * t / self.cfg.unstable_period_s)
        return temp
