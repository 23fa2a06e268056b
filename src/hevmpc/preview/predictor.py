"""Predictor folders, the shipped predictor, forecasters by kind, and the forecast preview.

A predictor folder (``hevmpc predict fit``) holds ``predictor.json``: the kind (``markov`` or
``decay`` or ``nn``), the route and sample time it was fitted for, the drives, and the fitted numbers (a
chain's counts as sparse ``[speed bin, accel bin, next accel bin, count]`` rows). A forecaster is
refused (``InputError``) for a vehicle of another sample time or a route drive of another route.
The package ships a ``markov`` and an ``nn`` one for the default route (``default_markov.json``,
``default_nn.json``), fitted on the built-in trained drives ``route-trained-01 .. 06``
(regenerate: ``hevmpc predict fit --kind KIND --out DIR`` and copy ``DIR/predictor.json``).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import Cycle
from hevmpc.errors import InputError
from hevmpc.preview.forecasters import (
    ConstantForecaster,
    DecayForecaster,
    FloatArray,
    Forecaster,
    MarkovBins,
    MarkovChain,
    MarkovForecaster,
    fit_decay,
    fit_markov,
    forecast_drive,
    forecast_rmse_mps,
    true_future,
)
from hevmpc.preview.neural import FIT_ITERATIONS, NeuralForecaster, fit_neural
from hevmpc.vehicle.vehicle import Vehicle

Fitted = DecayForecaster | MarkovForecaster | NeuralForecaster

PERFECT = "perfect"
PREVIEW_KINDS = (PERFECT, "constant", "decay", "markov", "nn")
FITTED_KINDS = ("markov", "decay", "nn")
PREDICTOR_FILE = "predictor.json"
FORMAT = "hevmpc-predictor-1"
SHIPPED = {"markov": "default_markov.json", "nn": "default_nn.json"}
_ROUTE_SOURCE = re.compile(r"SUMO drive of route (\S+)")


def route_of(cycle: Cycle) -> str | None:
    """The route a drive was made on (route drives name it in their source), else None."""
    match = _ROUTE_SOURCE.search(cycle.source)
    return match.group(1) if match else None


def training_route(drives: Sequence[Cycle]) -> str | None:
    """The route the drives share (a fitted forecaster is tied to it), or None."""
    routes = {route_of(c) for c in drives}
    return routes.pop() if len(routes) == 1 else None


def fit_forecaster(
    kind: str, drives: Sequence[Cycle], horizon: int = 10, *, nn_iterations: int = FIT_ITERATIONS
) -> Fitted:
    """A forecaster of a fitted kind (``FITTED_KINDS``) fitted on the drives, tied to the route
    they share (``hevmpc predict fit``; the study's preview stage on its trained drives)."""
    route = training_route(drives)
    if kind == "markov":
        return MarkovForecaster(fit_markov(drives, route=route))
    if kind == "nn":
        return fit_neural(drives, horizon, route=route, iterations=nn_iterations)
    if kind == "decay":
        return fit_decay(drives, horizon, route=route)
    raise InputError(f"kind {kind!r}: not one of {', '.join(FITTED_KINDS)}")


def pooled_rmse_mps(forecaster: Forecaster, cycles: Sequence[Cycle], horizon: int) -> list[float]:
    """Speed RMSE (m/s) of each horizon element pooled over the drives' steps (steps past a
    drive's end left out; element 0 is exact), each drive forecast as the simulator does it."""
    sq = np.zeros(horizon)
    count = np.zeros(horizon)
    for cycle in cycles:
        speed, _ = forecast_drive(forecaster, cycle, horizon, route_known=route_of(cycle) is not None)
        err = (speed - true_future(cycle, horizon)) ** 2
        sq += np.nansum(err, axis=0)
        count += np.isfinite(err).sum(axis=0)
    return [math.sqrt(s / c) if c else 0.0 for s, c in zip(sq.tolist(), count.tolist(), strict=True)]


def predictor_data(forecaster: Fitted) -> dict[str, Any]:
    """The JSON of a fitted forecaster (what ``save_predictor`` writes)."""
    if isinstance(forecaster, NeuralForecaster):
        return {
            "format": FORMAT,
            "kind": "nn",
            **forecaster.provenance,
            "weights": {k: np.round(v, 7).tolist() for k, v in forecaster.weights().items()},
        }
    if isinstance(forecaster, MarkovForecaster):
        c = forecaster.chain
        nz = np.argwhere(c.counts > 0)
        return {
            "format": FORMAT,
            "kind": "markov",
            "route": c.route,
            "sample_time_s": c.sample_time_s,
            "drives": c.drives,
            "bins": asdict(c.bins),
            "time_constant_s": c.time_constant_s,
            "counts": [[int(s), int(i), int(j), int(c.counts[s, i, j])] for s, i, j in nz],
            "sum_next_accel": [
                [int(s), int(i), round(float(c.sum_next_accel[s, i]), 6)]
                for s, i in np.argwhere(c.counts.sum(axis=2) > 0)
            ],
        }
    p = forecaster.provenance
    return {
        "format": FORMAT,
        "kind": "decay",
        "route": p.get("route"),
        "sample_time_s": p.get("sample_time_s"),
        "drives": p.get("drives", []),
        "horizon_fitted": p.get("horizon_fitted"),
        "time_constant_s": forecaster.time_constant_s,
    }


def save_predictor(forecaster: Fitted, out_dir: str | Path) -> Path:
    """Write ``predictor.json`` into ``out_dir``."""
    path = Path(out_dir) / PREDICTOR_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(predictor_data(forecaster), separators=(",", ":")) + "\n")
    return path


def _from_data(data: Any, label: str, *, sample: bool, seed: int) -> Fitted:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{label}: not a predictor (format is not {FORMAT!r})")
    try:
        kind = data["kind"]
        dt = float(data["sample_time_s"])
        route = data.get("route")
        if kind == "decay":
            return DecayForecaster(
                float(data["time_constant_s"]),
                sample_time_s=dt,
                route=route,
                horizon_fitted=data.get("horizon_fitted"),
                drives=list(data.get("drives", [])),
            )
        if kind == "nn":
            provenance = {k: v for k, v in data.items() if k not in ("format", "kind", "weights")}
            weights = {k: np.asarray(v, dtype=float) for k, v in data["weights"].items()}
            return NeuralForecaster(weights, **provenance)
        if kind != "markov":
            raise InputError(f"{label}: kind {kind!r} is not one of {', '.join(FITTED_KINDS)}")
        bins = MarkovBins(**data["bins"])
        counts = np.zeros((bins.n_speed, bins.n_accel, bins.n_accel), dtype=np.int64)
        for s, i, j, n in data["counts"]:
            counts[s, i, j] = n
        sums = np.zeros((bins.n_speed, bins.n_accel))
        for s, i, x in data["sum_next_accel"]:
            sums[s, i] = x
        if (counts < 0).any() or not np.isfinite(sums).all() or not dt > 0:
            raise ValueError("negative count, non-finite sum or sample time")
        chain = MarkovChain(
            bins, counts, sums, float(data["time_constant_s"]), dt, route, list(data["drives"])
        )
        return MarkovForecaster(chain, sample=sample, seed=seed)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{label}: malformed predictor ({type(exc).__name__}: {exc})") from None


def load_predictor(
    path: str | Path, *, sample: bool = False, seed: int = 0
) -> DecayForecaster | MarkovForecaster | NeuralForecaster:
    """A forecaster from a predictor folder (or its ``predictor.json``)."""
    path = Path(path)
    file = path / PREDICTOR_FILE if path.is_dir() else path
    try:
        data = json.loads(file.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no {PREDICTOR_FILE} (not a predictor folder)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{file}: cannot read predictor ({exc})") from None
    return _from_data(data, str(file), sample=sample, seed=seed)


def shipped_predictor(*, sample: bool = False, seed: int = 0) -> MarkovForecaster:
    """The Markov forecaster shipped for the default route."""
    forecaster = _shipped("markov", sample=sample, seed=seed)
    assert isinstance(forecaster, MarkovForecaster)
    return forecaster


def _shipped(kind: str, *, sample: bool = False, seed: int = 0) -> Fitted:
    name = SHIPPED[kind]
    text = resources.files("hevmpc.preview").joinpath(name).read_text()
    return _from_data(json.loads(text), f"hevmpc/preview/{name}", sample=sample, seed=seed)


def make_forecaster(
    kind: str, predictor: str | Path | None = None, *, sample: bool = False, seed: int = 0
) -> Forecaster | None:
    """The forecaster of a kind (None for ``perfect``): ``markov`` and ``decay`` from
    ``predictor`` when given, else the shipped chain / the documented default time constant."""
    if kind not in PREVIEW_KINDS:
        raise InputError(f"preview {kind!r}: not one of {', '.join(PREVIEW_KINDS)}")
    if predictor is not None and kind not in FITTED_KINDS:
        raise InputError(
            f"a predictor does not apply to preview {kind!r} (only to {', '.join(FITTED_KINDS)})"
        )
    if kind == PERFECT:
        return None
    if kind == "constant":
        return ConstantForecaster()
    if predictor is not None:
        forecaster = load_predictor(predictor, sample=sample, seed=seed)
        if forecaster.kind != kind:
            raise InputError(f"{predictor}: a {forecaster.kind} predictor, not a {kind} one")
        return forecaster
    return DecayForecaster() if kind == "decay" else _shipped(kind, sample=sample, seed=seed)


def check_forecaster(forecaster: Forecaster, vehicle: Vehicle, cycle: Cycle) -> None:
    """Refuse a forecaster fitted for another sample time, or another route than the drive's."""
    dt = forecaster.sample_time_s
    if dt is not None and abs(float(dt) - vehicle.sample_time_s) > 1e-12:
        raise InputError(
            f"{forecaster.kind} predictor fitted for a sample time of {dt} s, the vehicle's is "
            f"{vehicle.sample_time_s} s"
        )
    drive_route = route_of(cycle)
    if forecaster.route is not None and drive_route is not None and drive_route != forecaster.route:
        raise InputError(
            f"{forecaster.kind} predictor fitted on route {forecaster.route!r}, drive {cycle.name!r} "
            f"is on route {drive_route!r}"
        )


@dataclass(frozen=True)
class ForecastPreview:
    """The preview windows a forecast makes (as ``hevmpc.sim.simulator.preview_windows``), its
    speed RMSE by horizon element and the forecaster's kind. ``hevmpc.sim.simulate`` takes one
    made beforehand, e.g. a whole drive's forecast cut to a part of it (``rows``)."""

    windows: dict[str, np.ndarray]
    rmse_mps: list[float]
    kind: str

    def rows(self, start: int, stop: int) -> ForecastPreview:
        """The forecast of steps ``start`` .. ``stop - 1`` (as made on the whole drive: a forecaster
        that reads the history or the route position saw all of it); the RMSE stays the drive's."""
        return ForecastPreview({k: v[start:stop] for k, v in self.windows.items()}, self.rmse_mps, self.kind)


def forecast_preview(
    vehicle: Vehicle, cycle: Cycle, forecaster: Forecaster, horizon: int, fields: tuple[str, ...]
) -> ForecastPreview:
    """Each step's forecast through ``Vehicle.demand_from_speed`` (the grade held at the
    current step's: no kind forecasts the road), as (n_steps, N) windows of ``fields``."""
    check_forecaster(forecaster, vehicle, cycle)
    speed, accel = forecast_drive(forecaster, cycle, horizon, route_known=route_of(cycle) is not None)
    grade_now = 0.5 * (cycle.grade_pct[1:] + cycle.grade_pct[:-1])
    grade: FloatArray = np.repeat(grade_now[:, None], horizon, axis=1)
    demand = vehicle.demand_from_speed(speed.ravel(), accel.ravel(), grade.ravel(), cycle)
    shape = speed.shape
    windows = {}
    for name in fields:
        values = np.asarray(getattr(demand, name)).reshape(shape)
        values.setflags(write=False)
        windows[name] = values
    return ForecastPreview(windows, forecast_rmse_mps(speed, cycle), forecaster.kind)
