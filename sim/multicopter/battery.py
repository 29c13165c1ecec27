"""The simulated quadrotor's battery: a LiPo pack drained by the power the rotors draw.

Electric power is proportional to thrust^1.5 (momentum theory), 1.0 at hover, so a full pack lasts
``battery_hover_life_s`` at hover; on the ground with the motors armed it draws 0.08 of it, disarmed
``battery_idle_power_ratio``. The voltage follows a LiPo open-circuit curve (4.2 V full, 3.3 V empty
per cell) minus a sag proportional to the load.
"""

from __future__ import annotations

import math

from sim.multicopter.params import GRAVITY_M_S2, VehicleParams

__all__ = ["Battery"]


class Battery:
    """State of charge (``fraction``, 0–1), the present load (``power_ratio``, 1 = hover) and the
    charge used (``consumed_mah``)."""

    def __init__(self) -> None:
        self.fraction = 1.0
        self.power_ratio = 0.0
        self.consumed_mah = 0.0

    def drain(self, P: VehicleParams, h: float, armed: bool, on_ground: bool, acc_ctrl: list[float]) -> None:
        """Draw ``h`` s of power for the control acceleration ``acc_ctrl`` (m/s², ENU, without gravity)."""
        if armed:
            thrust = math.sqrt(acc_ctrl[0] ** 2 + acc_ctrl[1] ** 2 + (acc_ctrl[2] + GRAVITY_M_S2) ** 2) / GRAVITY_M_S2
            self.power_ratio = max(0.05, thrust) ** 1.5 if not on_ground else 0.08
        else:
            self.power_ratio = P.battery_idle_power_ratio
        used = h * self.power_ratio / P.battery_hover_life_s
        self.fraction = max(0.0, self.fraction - used)
        self.consumed_mah += used * P.battery_capacity_mah

    def set_fraction(self, fraction: float) -> None:
        """Set the state of charge (0–1)."""
        f = float(fraction)
        if not 0.0 <= f <= 1.0:
            raise ValueError(f"fraction must be within [0, 1], got {fraction}")
        self.fraction = f

    def voltage_v(self, P: VehicleParams, armed: bool) -> float:
        """Pack voltage (V): the open-circuit curve minus the sag under the present load."""
        soc = self.fraction
        ocv = 3.3 + 0.45 * soc + 0.45 * soc**3  # 4.2 V full, 3.3 V empty per cell
        sag = P.battery_sag_v_per_cell * self.power_ratio if armed else 0.0
        return P.battery_cells * (ocv - sag)

    def current_a(self, P: VehicleParams) -> float:
        """Current (A): the hover current drains the capacity in ``battery_hover_life_s``."""
        hover_a = P.battery_capacity_mah / 1000.0 / (P.battery_hover_life_s / 3600.0)
        return hover_a * self.power_ratio
