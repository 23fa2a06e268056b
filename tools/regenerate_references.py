"""Rewrite the stored reference trajectories of ``tests/regression/references/`` on purpose.

``tests/regression/test_reference_trajectories.py`` runs rule, ECMS, A-ECMS, NMPC and DP on a
6-minute piece of UDDS and a synthetic urban cycle and compares u, SOC and the fuel rate, step by
step, with the runs stored here, to stated tolerances (``tests/regression/reference_runs.py``).

When to run it: after a change that is *meant* to move a strategy's numbers, and only then: new
defaults (``default_strategies.toml``, ``default_nmpc.toml``, ``default_dp.toml``), a regenerated
default lambda (``hevmpc/dp/default_lambda.json``, ``tools/make_default_lambda.py``), the default
vehicle's parameters or maps, the plant's or the models' equations, a new CasADi. A failing test
after a change that should have left the numbers alone (a refactoring, a speed-up) is a bug to
find, not a reference to rewrite.

How: regenerate, read the printed changes (largest difference per column against the stored run,
and whether it was beyond the tolerance), and commit the ``.npz`` files together with the change
that moved them, saying in the message why they moved.

    .venv/bin/python tools/regenerate_references.py [--strategies rule,nmpc] [--cycles udds,urban]
    .venv/bin/python tools/regenerate_references.py --check     # compare only; exit 1 if beyond

The files record how they were made (``about``: the policy's settings, the vehicle's hash, the
commit and the versions); each is a few KB (compressed float64 columns).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import casadi
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the cases are defined once, beside the test

from tests.regression.reference_runs import (  # noqa: E402
    CYCLES,
    REFERENCE_DIR,
    STRATEGIES,
    TOLERANCES,
    beyond,
    differences,
    load,
    path,
    run,
    save,
)

import hevmpc  # noqa: E402
from hevmpc import __version__  # noqa: E402
from hevmpc.vehicle.vehicle import Vehicle  # noqa: E402


def _commit() -> str:
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True, timeout=30
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    package = Path(hevmpc.__file__).resolve().parent
    if not package.is_relative_to(REPO):  # e.g. PYTHONPATH=an export of a commit
        return f"{done.stdout.strip()} (hevmpc imported from {package}, not from this checkout)"
    return done.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")


def _names(text: str | None, known: tuple[str, ...], what: str) -> list[str]:
    if text is None:
        return list(known)
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise SystemExit(f"--{what}: unknown or none: {', '.join(unknown)} (known: {', '.join(known)})")
    return names


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strategies", help=f"comma-separated subset of {','.join(STRATEGIES)}")
    parser.add_argument("--cycles", help=f"comma-separated subset of {','.join(CYCLES)}")
    parser.add_argument("--check", action="store_true", help="compare with the stored runs only")
    args = parser.parse_args()
    strategies = _names(args.strategies, STRATEGIES, "strategies")
    cycles = _names(args.cycles, tuple(CYCLES), "cycles")
    vehicle = Vehicle.default()
    made = {
        "made_by": "tools/regenerate_references.py",
        "commit": _commit(),
        "versions": {"hevmpc": __version__, "numpy": np.__version__, "casadi": casadi.__version__},
    }
    failed = False
    for strategy in strategies:
        for cycle_name in cycles:
            columns, about = run(strategy, cycle_name, vehicle)
            name = path(strategy, cycle_name).name
            if path(strategy, cycle_name).exists():
                stored, _ = load(strategy, cycle_name)
                diffs = differences(columns, stored)
                over = beyond(TOLERANCES[strategy], diffs)
                failed |= bool(over)
                change = ", ".join(f"{k} {v:.3g}" for k, v in diffs.items())
                print(f"{name}: {'BEYOND tolerance' if over else 'within tolerance'}: {change}")
            else:
                failed = True
                print(f"{name}: new")
            if not args.check:
                save(columns, strategy, cycle_name, {**about, **made})
    total = sum(p.stat().st_size for p in REFERENCE_DIR.glob("*.npz"))
    print(f"{'checked' if args.check else 'written'}: {REFERENCE_DIR} ({total / 1024:.0f} KB)")
    return 1 if args.check and failed else 0


if __name__ == "__main__":
    sys.exit(main())
