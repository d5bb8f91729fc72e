"""Probe: the battery current of the JSBSim F450's motors against the ESC command, and the fit
of ``sim_bridge.battery.MOTOR_CURRENT_FIT`` (regenerate it with
``python -m scenarios.probe_battery``).

The F450's engines are JSBSim brushless DC motors (``engine/DJI_E305.xml``: Kv 960 rpm/V,
coil 0.117 ohm, no-load 0.45 A, 14.63 V at full command). JSBSim applies ``u * 14.63 V`` to the
coil and reports the coil current as ``propulsion/engine[i]/current-amperes``. An ESC is a
switching regulator: the pack delivers the same power at its own voltage, so the battery-side
current of one motor is ``u * I_coil`` (ideal ESC, pack at the 14.63 V the model assumes).

The probe holds the airframe down (JSBSim's ``forces/hold-down``: static air, the hover
condition) at each command for 2 s (about 50 motor time constants) and reads the settled
current; ``fit`` is the least-squares cubic through the origin.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.airframe import F450Airframe

PROBE_COMMANDS = tuple(round(0.05 * k, 2) for k in range(1, 21))
"""ESC commands probed (0.05 to 1.0)."""
SETTLE_S = 2.0
"""Seconds at each command before the current is read."""


def probe(commands: tuple[float, ...] = PROBE_COMMANDS) -> list[tuple[float, float, float]]:
    """(u, coil current A, battery-side current A) of one motor at each command, held down."""
    af = F450Airframe()
    af.fdm["forces/hold-down"] = 1
    rows = []
    for u in commands:
        af.set_motor_commands(u, u, u, u)
        for _ in range(int(round(SETTLE_S / af.dt))):
            af.step()
        coil = af.fdm["propulsion/engine[0]/current-amperes"]
        rows.append((u, coil, u * coil))
    return rows


def fit(rows: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    """(c1, c2, c3) of the battery current I(u) = u (c1 + c2 u + c3 u^2): the quadratic
    least-squares fit of the coil current, times u (so the fit is zero at zero command and
    keeps the coil fit's small absolute error where u is small)."""
    u = np.array([r[0] for r in rows])
    i = np.array([r[1] for r in rows])
    a = np.stack([np.ones_like(u), u, u * u], axis=1)
    c, *_ = np.linalg.lstsq(a, i, rcond=None)
    return float(c[0]), float(c[1]), float(c[2])


def main() -> None:
    rows = probe()
    c1, c2, c3 = fit(rows)
    print(" u     coil A   battery A   fit A")
    for u, coil, bat in rows:
        print(f"{u:4.2f}  {coil:7.3f}  {bat:8.3f}  {u * (c1 + c2 * u + c3 * u * u):8.3f}")
    print(f"MOTOR_CURRENT_FIT = ({c1:.4f}, {c2:.4f}, {c3:.4f})  # A per motor: u (c1 + c2 u + "
          "c3 u^2)")


if __name__ == "__main__":
    main()
