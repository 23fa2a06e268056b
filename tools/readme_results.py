"""Print the README's result tables from a study run folder (so the README quotes the run).

    .venv/bin/python tools/readme_results.py runs/default

Prints the headline table (every strategy against the DP held to each run's own final SOC,
J1711), the ablation table, the preview table (the NMPC and the DNN on each forecast beside the
perfect preview and the A-ECMS) with the forecasts' speed RMSE by horizon step, and Table III,
exactly as the run's report has them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hevmpc.reports.report import (
    ablation_table,
    forecast_rmse_table,
    headline_table,
    opening,
    preview_table,
    timing_table,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the --out folder of hevmpc run")
    args = parser.parse_args()
    stages = args.run / "stages"
    results = json.loads((stages / "evaluate" / "results.json").read_text())
    pil_file = stages / "pil" / "pil.json"
    pil = json.loads(pil_file.read_text()) if pil_file.exists() else None
    preview_dir = stages / "preview"
    preview, rmse = [], None
    if (preview_dir / "results.json").exists():
        preview = json.loads((preview_dir / "results.json").read_text())
        rmse = json.loads((preview_dir / "rmse.json").read_text())
    print(opening(results, quick=False), end="\n\n")
    tables = (
        headline_table(results),
        ablation_table(results),
        preview_table(results, preview, rmse),
        forecast_rmse_table(rmse) if rmse else None,
        timing_table(results, pil),
    )
    for table in tables:
        if table is not None:
            print(table.markdown())


if __name__ == "__main__":
    main()
