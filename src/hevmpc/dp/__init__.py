"""The offline optimum and the equivalence factor it yields (paper Eqs. 5-7; docs/dp.md).

- ``solve_dp(vehicle, cycle, soc0=..., settings=...) -> DpResult``: DP over a SOC grid and time,
  on the plant model (default) or the control-oriented model; ``DpProblem`` to build once and
  solve for several initial SOCs.
- ``DpPolicy``: ``--strategy dp``, the optimum replayed through the one simulator.
- ``run_dp`` / ``dp_study``: the optimum, its replay, lambda fits and the ``hevmpc dp`` files.
- ``lambda_profile``, ``fit_lambda``: dJ/dSOC averaged over time and fitted;
  ``EquivalenceFactor``: lambda(SOC) and ``lambda.json``.

Names are imported on first use, so ``import hevmpc.dp`` stays light for the CLI.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DpProblem": "hevmpc.dp.solver",
    "DpResult": "hevmpc.dp.solver",
    "DpInfeasibleError": "hevmpc.dp.solver",
    "solve_dp": "hevmpc.dp.solver",
    "DpSettings": "hevmpc.dp.settings",
    "default_dp_settings": "hevmpc.dp.settings",
    "load_dp_settings": "hevmpc.dp.settings",
    "DpPolicy": "hevmpc.dp.policy",
    "DpRun": "hevmpc.dp.study",
    "run_dp": "hevmpc.dp.study",
    "dp_study": "hevmpc.dp.study",
    "LambdaProfile": "hevmpc.dp.lambda_fit",
    "lambda_profile": "hevmpc.dp.lambda_fit",
    "fit_lambda": "hevmpc.dp.lambda_fit",
    "EquivalenceFactor": "hevmpc.policies.equivalence",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'hevmpc.dp' has no attribute {name!r}")
