"""The drive-cycle type, its validation and its CSV form (SPEC: Drive-cycle files).

A cycle is a speed trace on a uniform time grid starting at 0 s, with an optional road grade.
Every way into a cycle (CSV, arrays, built-ins, route drives) goes through ``Cycle.from_arrays``,
so the same rules hold everywhere. A bad file raises ``InputError`` with one line naming the file,
the row (the line number in the file, the header being row 1) and the column.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hevmpc.errors import InputError

FloatArray = NDArray[np.float64]

KPH_TO_MPS = 1.0 / 3.6
MPH_TO_MPS = 0.44704
SPEED_COLUMNS = {"speed_mps": 1.0, "speed_kph": KPH_TO_MPS, "speed_mph": MPH_TO_MPS}
KNOWN_COLUMNS = {"time_s", "grade_pct", *SPEED_COLUMNS}
MAX_SPEED_MPS = 70.0
"""Above this a file is taken to be in the wrong unit (a km/h trace read as m/s)."""
MAX_ACCEL_MPS2 = 5.0
"""Beyond this in either direction a trace is not a road vehicle's."""
MAX_GRADE_PCT = 40.0
"""Beyond this in either direction a grade is not a road's but a unit or data error: the steepest
public street, Baldwin Street in Dunedin, rises 34.8 % (Guinness World Records, 2020)."""
MAX_TIME_GAP_S = 120.0
"""Longest time between two rows. Linear interpolation fills a gap with invented driving; the
longest straight piece of a standard cycle's piecewise-linear definition (the NEDC's 69 s cruise at
50 km/h) fits with margin, a longer hole is a logger dropout or a time column in the wrong unit."""
MAX_DURATION_S = 24 * 3600.0
"""Longest trace: a day of driving. The built-in cycles and route drives last up to ~1,800 s; the
bound keeps a mistyped time from becoming millions of samples (memory) before anything runs."""
MIN_SAMPLE_TIME_S = 0.01
"""Shortest sample time of the uniform grid: the plant is quasi-static (maps, no transients), so
finer steps resolve nothing it models, and a day at this step stays under ten million samples."""
DEFAULT_SAMPLE_TIME_S = 1.0


@dataclass(frozen=True, eq=False)
class Cycle:
    """A validated speed trace on a uniform grid: ``time_s[k] = k * sample_time_s``."""

    name: str
    speed_mps: FloatArray
    grade_pct: FloatArray
    sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    source: str = ""
    metadata: dict[str, object] = field(default_factory=dict)

    @property
    def time_s(self) -> FloatArray:
        """Time of each sample in s, from 0 s: ``k * sample_time_s``."""
        return np.arange(len(self.speed_mps), dtype=float) * self.sample_time_s

    @property
    def n_points(self) -> int:
        """Number of samples, one more than ``n_steps``."""
        return len(self.speed_mps)

    @property
    def n_steps(self) -> int:
        """Number of sample intervals, the steps a simulation takes."""
        return len(self.speed_mps) - 1

    @property
    def duration_s(self) -> float:
        """Length of the trace in s: ``n_steps * sample_time_s``."""
        return self.n_steps * self.sample_time_s

    @property
    def distance_km(self) -> float:
        """Distance by the trapezoidal rule: the vehicle moves at the mean speed of each step."""
        v = self.speed_mps
        return float(np.sum(0.5 * (v[1:] + v[:-1])) * self.sample_time_s / 1000.0)

    @property
    def accel_mps2(self) -> FloatArray:
        """Acceleration of each step, forward difference: length ``n_steps``."""
        return np.diff(self.speed_mps) / self.sample_time_s

    @property
    def mean_speed_mps(self) -> FloatArray:
        """Mean speed of each step: length ``n_steps``."""
        return 0.5 * (self.speed_mps[1:] + self.speed_mps[:-1])

    @property
    def stops(self) -> int:
        """Number of times the vehicle comes to a standstill after moving."""
        moving = self.speed_mps > 0.1
        return int(np.sum(moving[:-1] & ~moving[1:]))

    @classmethod
    def from_arrays(
        cls,
        name: str,
        time_s: ArrayLike,
        speed_mps: ArrayLike,
        grade_pct: ArrayLike | None = None,
        *,
        sample_time_s: float = DEFAULT_SAMPLE_TIME_S,
        source: str = "",
        metadata: dict[str, object] | None = None,
    ) -> Cycle:
        """Validate a trace and resample it to the uniform grid by linear interpolation."""
        t = np.asarray(time_s, dtype=float)
        v = np.asarray(speed_mps, dtype=float)
        g = np.zeros_like(v) if grade_pct is None else np.asarray(grade_pct, dtype=float)
        rows = np.arange(len(t)) + 2  # file rows: header is row 1
        _check_trace(name, t, v, g, rows, "speed_mps")
        where = source or name  # a file's errors name the file
        if not (math.isfinite(sample_time_s) and sample_time_s >= MIN_SAMPLE_TIME_S):
            raise InputError(
                f"{where}: sample time must be at least {MIN_SAMPLE_TIME_S:g} s, got {sample_time_s}"
            )
        t_rel = t - t[0]
        n = math.floor(t_rel[-1] / sample_time_s + 1e-9) + 1
        grid = np.arange(n) * sample_time_s
        if n == len(t) and np.allclose(grid, t_rel, rtol=0.0, atol=1e-9):
            v_u, g_u = v.copy(), g.copy()
        else:
            v_u, g_u = np.interp(grid, t_rel, v), np.interp(grid, t_rel, g)
        if n < 2:
            raise InputError(f"{where}: shorter than one sample time ({sample_time_s} s)")
        v_u[np.abs(v_u) < 1e-12] = 0.0
        v_u.setflags(write=False)
        g_u.setflags(write=False)
        return cls(name, v_u, g_u, sample_time_s, source, dict(metadata or {}))

    @classmethod
    def from_csv(
        cls, path: str | Path, *, name: str | None = None, sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    ) -> Cycle:
        """Read a cycle file (SPEC: Drive-cycle files); the name defaults to the file's stem."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{path}: cannot read cycle file ({exc})") from None
        return cls.from_csv_text(text, label=str(path), name=name or path.stem, sample_time_s=sample_time_s)

    @classmethod
    def from_csv_text(
        cls, text: str, *, label: str, name: str, sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    ) -> Cycle:
        """Parse the text of a cycle file, naming ``label`` in every error; speed is converted to m/s."""
        text = text.lstrip("\ufeff")
        lines = [row for row in csv.reader(io.StringIO(text))]
        rows = [(i + 1, r) for i, r in enumerate(lines) if r and any(c.strip() for c in r)]
        if not rows:
            raise InputError(f"{label}: empty file")
        header_row, header = rows[0]
        columns = [c.strip() for c in header]
        unknown = [c for c in columns if c not in KNOWN_COLUMNS]
        if unknown:
            raise InputError(
                f"{label}: row {header_row}, column {unknown[0]!r}: unknown column "
                f"(expected time_s, one of {', '.join(SPEED_COLUMNS)}, optional grade_pct)"
            )
        if len(set(columns)) != len(columns):
            raise InputError(f"{label}: row {header_row}: a column appears twice")
        if "time_s" not in columns:
            raise InputError(f"{label}: row {header_row}: missing column 'time_s'")
        speed_cols = [c for c in columns if c in SPEED_COLUMNS]
        if len(speed_cols) != 1:
            what = "missing a speed column" if not speed_cols else "more than one speed column"
            raise InputError(f"{label}: row {header_row}: {what} (one of {', '.join(SPEED_COLUMNS)})")
        data = rows[1:]
        if len(data) < 2:
            raise InputError(f"{label}: needs at least two data rows, found {len(data)}")
        values = np.empty((len(data), len(columns)))
        for k, (row_no, cells) in enumerate(data):
            if len(cells) != len(columns):
                raise InputError(f"{label}: row {row_no}: {len(cells)} cells, expected {len(columns)}")
            for j, cell in enumerate(cells):
                try:
                    x = float(cell)
                except ValueError:
                    raise InputError(
                        f"{label}: row {row_no}, column {columns[j]!r}: not a number: {cell.strip()!r}"
                    ) from None
                if not math.isfinite(x):
                    raise InputError(
                        f"{label}: row {row_no}, column {columns[j]!r}: not finite: {cell.strip()!r}"
                    )
                values[k, j] = x
        row_numbers = np.array([r for r, _ in data])
        speed_col = speed_cols[0]
        t = values[:, columns.index("time_s")]
        v = values[:, columns.index(speed_col)] * SPEED_COLUMNS[speed_col]
        g = values[:, columns.index("grade_pct")] if "grade_pct" in columns else None
        _check_trace(label, t, v, np.zeros_like(v) if g is None else g, row_numbers, speed_col)
        return cls.from_arrays(name, t, v, g, sample_time_s=sample_time_s, source=label)

    def to_csv(self, path: str | Path) -> None:
        """Write ``time_s, speed_mps, grade_pct`` with round-trip precision."""
        Path(path).write_text(self.to_csv_text())

    def to_csv_text(self) -> str:
        """The text ``to_csv`` writes: a ``time_s,speed_mps,grade_pct`` header and one row a sample."""
        lines = ["time_s,speed_mps,grade_pct"]
        for t, v, g in zip(self.time_s, self.speed_mps, self.grade_pct, strict=True):
            lines.append(f"{t:.10g},{v:.10g},{g:.10g}")
        return "\n".join(lines) + "\n"

    def describe(self) -> dict[str, object]:
        """Name, duration (s), distance (km, rounded to 4 decimals) and source: one row of a listing."""
        return {
            "name": self.name,
            "duration_s": self.duration_s,
            "distance_km": round(self.distance_km, 4),
            "source": self.source,
        }


def _check_trace(
    label: str, t: FloatArray, v: FloatArray, g: FloatArray, rows: NDArray[np.int_], speed_col: str
) -> None:
    if len(t) < 2:
        raise InputError(f"{label}: needs at least two samples, found {len(t)}")
    if len(v) != len(t) or len(g) != len(t):
        raise InputError(f"{label}: time, speed and grade differ in length")
    for name, arr in (("time_s", t), (speed_col, v), ("grade_pct", g)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise InputError(f"{label}: row {rows[bad[0]]}, column {name!r}: not finite")
    bad = np.flatnonzero(v < 0)
    if bad.size:
        raise InputError(f"{label}: row {rows[bad[0]]}, column {speed_col!r}: negative speed")
    bad = np.flatnonzero(v > MAX_SPEED_MPS)
    if bad.size:
        raise InputError(
            f"{label}: row {rows[bad[0]]}, column {speed_col!r}: speed {v[bad[0]]:.4g} m/s above "
            f"{MAX_SPEED_MPS:g} m/s (wrong unit?)"
        )
    bad = np.flatnonzero(np.abs(g) > MAX_GRADE_PCT)
    if bad.size:
        raise InputError(
            f"{label}: row {rows[bad[0]]}, column 'grade_pct': grade {g[bad[0]]:.4g} % beyond "
            f"+-{MAX_GRADE_PCT:g} %"
        )
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        raise InputError(f"{label}: row {rows[bad[0] + 1]}, column 'time_s': time not strictly increasing")
    bad = np.flatnonzero(dt > MAX_TIME_GAP_S)
    if bad.size:
        raise InputError(
            f"{label}: row {rows[bad[0] + 1]}, column 'time_s': {dt[bad[0]]:.6g} s after the previous "
            f"row, more than {MAX_TIME_GAP_S:g} s"
        )
    bad = np.flatnonzero(t - t[0] > MAX_DURATION_S)
    if bad.size:
        raise InputError(
            f"{label}: row {rows[bad[0]]}, column 'time_s': {t[bad[0]] - t[0]:.6g} s after the first "
            f"row, longer than {MAX_DURATION_S:g} s"
        )
    accel = np.diff(v) / dt
    bad = np.flatnonzero(np.abs(accel) > MAX_ACCEL_MPS2)
    if bad.size:
        raise InputError(
            f"{label}: row {rows[bad[0] + 1]}, column {speed_col!r}: acceleration "
            f"{accel[bad[0]]:.3g} m/s^2 beyond {MAX_ACCEL_MPS2:g} m/s^2"
        )
