"""Print the README's result tables from a study run folder (so the README quotes the run).

    .venv/bin/python tools/readme_results.py runs/default

Prints the headline table (every strategy against the DP held to each run's own final SOC,
J1711), the ablation table and Table III, exactly as the run's report has them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hevmpc.reports.report import ablation_table, headline_table, opening, timing_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the --out folder of hevmpc run")
    args = parser.parse_args()
    stages = args.run / "stages"
    results = json.loads((stages / "evaluate" / "results.json").read_text())
    pil_file = stages / "pil" / "pil.json"
    pil = json.loads(pil_file.read_text()) if pil_file.exists() else None
    print(opening(results, quick=False), end="\n\n")
    for table in (headline_table(results), ablation_table(results), timing_table(results, pil)):
        if table is not None:
            print(table.markdown())


if __name__ == "__main__":
    main()
