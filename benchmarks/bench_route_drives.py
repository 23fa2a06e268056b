"""Drives per minute of ``generate_drives`` on the default 9.6 km route.

Goal (issue "route drives"): at least 10 drives a minute on 2 cores. Each repeat simulates a
fresh set of drives (new seeds) with one worker process per core, network build included, and
the median over the repeats is printed:

    .venv/bin/python benchmarks/bench_route_drives.py [--n 12] [--repeats 3] [--workers 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

from hevmpc.cycles.route import DEFAULT_ROUTE, generate_drives, load_route

GOAL_DRIVES_PER_MIN = 10.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=12, help="drives per repeat (default 12)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats (default 3)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    args = parser.parse_args()
    route = load_route(DEFAULT_ROUTE)
    rates = []
    for repeat in range(args.repeats):
        start = time.perf_counter()
        drive_set = generate_drives(route, args.n, seed=1000 + repeat, workers=args.workers)
        elapsed = time.perf_counter() - start
        rate = len(drive_set.drives) / elapsed * 60.0
        rates.append(rate)
        redraws = sum(len(i["redraws"]) for i in drive_set.info)
        print(
            f"repeat {repeat}: {args.n} drives in {elapsed:.1f} s = {rate:.1f} drives/min ({redraws} redrawn)"
        )
    median = statistics.median(rates)
    verdict = "meets" if median >= GOAL_DRIVES_PER_MIN else "MISSES"
    print(
        f"median: {median:.1f} drives/min with {args.workers} workers "
        f"({verdict} the goal of {GOAL_DRIVES_PER_MIN:g}/min)"
    )


if __name__ == "__main__":
    main()
