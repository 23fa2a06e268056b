"""Regenerate ``src/hevmpc/dp/default_lambda.json``, the equivalence factor the NMPC loads by default.

The default study's drives (``hevmpc/experiments/default_study.toml``, section ``[drives]``:
route, number of drives, untrained share, seed), simulated with ``hevmpc.cycles.route.generate_drives``;
only the trained ones are used. ``--method`` (default: ``default_dp.toml``'s ``lambda_method``):

- ``costate`` (the default): each trained drive's DP from SOC_ref with the final SOC held there,
  the median co-state along its optimum; lambda0 is their median, kb the restoring slope of
  ``default_dp.toml`` (``hevmpc.dp.study.costate_lambda``): the lambda the study's NMPC uses;
- ``average_drive``: the paper's recipe (Section II-C): the trained drives' average speed profile
  (by distance), DP on it, lambda'_t = dJ/dSOC averaged over time (Eq. 6), fitted (Eq. 7) in the
  ``lambda_form`` of ``default_dp.toml`` (or ``--form``), both fits' residuals in ``source``.

If the route drives cannot be made (no SUMO, no route package), the UDDS cycle is used instead and
``source`` says so. ``--cycle NAME`` uses a given cycle on purpose.

    .venv/bin/python tools/make_default_lambda.py [--form quadratic_linear] [--cycle NAME]
                                                  [--out FILE] [--figures DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from hevmpc.cycles.cycle import Cycle
from hevmpc.dp.settings import default_dp_settings, with_overrides
from hevmpc.dp.study import run_dp
from hevmpc.policies.equivalence import FORMS, EquivalenceFactor
from hevmpc.vehicle.vehicle import Vehicle

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src" / "hevmpc" / "dp" / "default_lambda.json"
FALLBACK_CYCLE = "udds"
log = logging.getLogger("make_default_lambda")


def route_average() -> tuple[Cycle, dict[str, object]]:
    """The default study's trained drives, averaged by distance."""
    from hevmpc.cycles.route import average_profile

    trained, provenance = trained_drives()
    return average_profile(trained), {
        **provenance,
        "profile": "average of the trained drives (hevmpc.cycles.route.average_profile)",
    }


def trained_drives() -> tuple[list[Cycle], dict[str, object]]:
    """The default study's trained drives and where they come from."""
    from hevmpc.cycles.route import generate_drives, load_route
    from hevmpc.experiments.config import load_study

    c = load_study().drives
    drives = generate_drives(
        load_route(c.route), c.n_drives, c.seed, untrained_fraction=c.untrained_fraction, progress=True
    )
    provenance = {
        "route": c.route,
        "n_drives": c.n_drives,
        "n_trained": len(drives.trained),
        "untrained_fraction": c.untrained_fraction,
        "seed": c.seed,
        "study": "hevmpc/experiments/default_study.toml [drives]",
        "generator": drives.generator,
    }
    return list(drives.trained), provenance


def _fallback_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean the route drives cannot be made here (anything else is a fault)."""
    try:
        from hevmpc.cycles.route import SumoNotFoundError
    except ImportError:
        return (ImportError,)
    return (ImportError, SumoNotFoundError)


def _write(factor: EquivalenceFactor, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    factor.to_json(tmp)
    EquivalenceFactor.from_json(tmp)  # round trip before it replaces the shipped file
    tmp.replace(path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("costate", "average_drive"), default=None)
    parser.add_argument("--form", choices=FORMS, default=None, help="average_drive: form to write")
    parser.add_argument("--cycle", default=None, help="use this cycle instead of the route's average drive")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--figures", type=Path, default=None, help="also write the DP's output folder here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    method = args.method or default_dp_settings().lambda_method
    if method == "costate" and args.cycle is None:
        from hevmpc.dp.study import costate_lambda

        drives, provenance = trained_drives()
        factor, table = costate_lambda(Vehicle.default(), drives)
        out = EquivalenceFactor(**{**factor.__dict__, "source": {**factor.source, **provenance}})
        _write(out, args.out)
        log.info(
            "%s: costate lambda0 %.1f g/SOC (spread %.1f), kb %.0f",
            args.out,
            out.lambda0,
            out.residual_rms,
            out.kb,
        )
        log.info(json.dumps(table, indent=2))
        return 0
    if args.cycle is not None:
        from hevmpc.cycles.registry import resolve_cycle

        cycle, provenance = resolve_cycle(args.cycle), {"profile": f"cycle {args.cycle} (given)"}
    else:
        try:
            cycle, provenance = route_average()
        except _fallback_errors() as exc:  # no route package or no SUMO: the documented fallback
            from hevmpc.cycles.standard import standard_cycle

            log.warning("route drives unavailable (%s); using %s", exc, FALLBACK_CYCLE)
            cycle = standard_cycle(FALLBACK_CYCLE)
            provenance = {"profile": f"{FALLBACK_CYCLE} (fallback: route drives unavailable: {exc})"}

    settings = with_overrides(default_dp_settings(), lambda_form=args.form, lambda_method="average_drive")
    run = run_dp(Vehicle.default(), cycle, settings=settings)
    if args.figures is not None:
        run.save(args.figures)
    factor = run.equivalence_factor
    source = {**factor.source, **provenance}
    out = EquivalenceFactor(**{**factor.__dict__, "source": source})
    _write(out, args.out)
    s = run.summary()
    log.info(
        "%s: %s on %s (%.0f s, %.2f km): DP %.4f kg, lambda0 %.1f, kb %.1f, ka %.1f g/SOC, rms %.2f",
        args.out,
        out.form,
        cycle.name,
        cycle.duration_s,
        cycle.distance_km,
        s["dp_fuel_kg"],
        out.lambda0,
        out.kb,
        out.ka,
        out.residual_rms,
    )
    log.info(json.dumps(source["fits"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
