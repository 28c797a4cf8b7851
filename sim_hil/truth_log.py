"""Truth log: every true sample of the simulation as CSV rows (one per step).

Columns: :data:`COLUMNS`; tuples are split into ``name_0``, ``name_1``, ...;
None is written as an empty cell and read back as None.  The first line is a
``# truth-log v1 vehicle=... scenario=... seed=...`` comment, the second the header.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO, Iterator

COLUMNS = (
    "t_s", "mode", "armed", "landed",
    "position_ned_m", "velocity_ned_m_s", "attitude_rpy_rad", "body_rates_rad_s",
    "battery_voltage_v", "battery_current_a", "battery_remaining_frac", "battery_consumed_ah", "battery_ocv_v",
    "pv_voltage_v", "pv_current_a", "pv_array_current_a", "pv_power_w", "pv_available_w",
    "load_power_w", "esc_power_w", "shaft_power_w", "mech_power_w", "pg_w", "pnon_mech", "pnon_elec",
    "motor_duty", "rotor_speed_rad_s", "esc_current_a", "rotor_thrust_n",
    "irradiance_w_m2", "poa_irradiance_w_m2", "cell_temp_c", "sun_elevation_rad", "wind_ned_m_s",
    "airspeed_m_s", "groundspeed_m_s",
)


class TruthLogWriter:
    """CSV writer of VehicleState rows; use as a context manager or call close()."""

    def __init__(self, path: str | Path, *, n_rotors: int | None = None, meta: str = "") -> None:
        self.path = Path(path)
        self._fh: IO[str] = self.path.open("w", newline="")
        self._w = csv.writer(self._fh)
        self._n = n_rotors
        self._meta = meta
        self._header_done = False
        self.rows = 0

    def _header(self, state) -> None:
        cols = []
        for c in COLUMNS:
            v = getattr(state, c)
            if isinstance(v, tuple):
                cols.extend(f"{c}_{i}" for i in range(len(v)))
            else:
                cols.append(c)
        self._fh.write(f"# truth-log v1 {self._meta}\n")
        self._w.writerow(cols)
        self._header_done = True

    def write(self, state) -> None:
        if not self._header_done:
            self._header(state)
        row = []
        for c in COLUMNS:
            v = getattr(state, c)
            if isinstance(v, tuple):
                row.extend(_fmt(x) for x in v)
            else:
                row.append(_fmt(v))
        self._w.writerow(row)
        self.rows += 1

    def __call__(self, sim) -> None:
        """Listener form: ``sim.add_listener(writer)`` logs every step's truth."""
        self.write(sim.truth())

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> "TruthLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _parse(v: str):
    if v == "":
        return None
    try:
        return float(v)
    except ValueError:
        return v


def read_truth_log(path: str | Path) -> list[dict[str, object]]:
    """Rows as dicts: numbers as float, tuples re-assembled (``position_ned_m`` -> tuple), None kept."""
    return list(iter_truth_log(path))


def iter_truth_log(path: str | Path) -> Iterator[dict[str, object]]:
    with Path(path).open(newline="") as fh:
        first = fh.readline()
        if not first.startswith("# truth-log"):
            raise ValueError(f"{path}: not a truth log (missing '# truth-log' first line)")
        rd = csv.reader(fh)
        header = next(rd)
        groups: dict[str, list[int]] = {}
        scalars: list[tuple[str, int]] = []
        for i, h in enumerate(header):
            base, _, idx = h.rpartition("_")
            if base in COLUMNS and idx.isdigit():
                groups.setdefault(base, []).append(i)
            else:
                scalars.append((h, i))
        for row in rd:
            d: dict[str, object] = {}
            for h, i in scalars:
                d[h] = _parse(row[i])
            for g, idxs in groups.items():
                vals = tuple(_parse(row[i]) for i in idxs)
                d[g] = None if all(v is None for v in vals) else vals
            for b in ("armed", "landed"):
                if isinstance(d.get(b), float):
                    d[b] = bool(d[b])
            yield d
