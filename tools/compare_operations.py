"""Print the paper and full operation studies side by side (issue 16) from two study run folders.

    .venv/bin/python tools/compare_operations.py runs/default runs/full_hybrid

Per drive set and strategy: the mean gap to each operation's own DP held to each run's final SOC,
the mean fuel, engine starts per km and the median decision time (``operations_table``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hevmpc.reports.report import operations_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paper", type=Path, help="the --out folder of the paper-operation study")
    parser.add_argument("full", type=Path, help="the --out folder of the full-operation study")
    args = parser.parse_args()
    runs = {
        name: json.loads((folder / "stages" / "evaluate" / "results.json").read_text())
        for name, folder in (("paper", args.paper), ("full", args.full))
    }
    print(operations_table(runs).markdown())


if __name__ == "__main__":
    main()
