"""The study's report: the paper's tables and figures from one run, as HTML and Markdown.

``index.html`` is static and self-contained (figures embedded as base64 PNG); ``report.md``
carries the same tables and links the PNG files beside it. Every number comes from the run's
``results.json`` and stage outputs; the paper's own figures (PARAMS.md) are set beside ours in a
section labelled as a different vehicle and route.
"""

from __future__ import annotations

import base64
import html
import json
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hevmpc.reports import figures
from hevmpc.vehicle.vehicle import Vehicle

SET_ORDER = ("trained", "untrained", "standard")
STRATEGY_ORDER = ("rule", "ecms", "nmpc", "dnn", "dp")
# The paper's own figures (PARAMS.md), for the comparison section: its vehicle and route.
PAPER = {
    "route_km": 9.6,
    "nmpc_vs_rule_fuel_saving_pct": 4.76,
    "dnn_vs_nmpc_fuel_gap_trained_pct": 0.3,
    "dnn_vs_nmpc_fuel_gap_untrained_pct": "0.5-4.2",
    "pil_ms": {"rule": (0.053, 0.055, 0.062), "nmpc": (14.80, 18.32, 178.67), "dnn": (0.063, 0.068, 0.072)},
}


def _gap_pct(run: dict[str, Any], reference: dict[str, Any]) -> float:
    return 100.0 * (run["fuel_kg_soc_corrected"] / reference["fuel_kg_soc_corrected"] - 1.0)


def _order(strategy: str) -> int:
    return STRATEGY_ORDER.index(strategy) if strategy in STRATEGY_ORDER else len(STRATEGY_ORDER)


class Table:
    def __init__(self, title: str, header: list[str], rows: list[list[Any]], note: str = "") -> None:
        self.title, self.header, self.rows, self.note = title, header, rows, note

    def markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |"]
        lines.append("| " + " | ".join("---" for _ in self.header) + " |")
        lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in self.rows]
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = "".join(
            "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in self.rows
        )
        note = f"<p class='note'>{html.escape(self.note)}</p>" if self.note else ""
        return f"<h3>{html.escape(self.title)}</h3><table><tr>{head}</tr>{body}</table>{note}"


def results_table(results: list[dict[str, Any]]) -> Table:
    """Table II: per drive and strategy, with SOC-corrected fuel and the gap to DP."""
    dp = {r["cycle"]: r["fuel_kg_soc_corrected"] for r in results if r["strategy"] == "dp"}
    rows = []
    for r in sorted(results, key=lambda r: (SET_ORDER.index(r["set"]), r["cycle"], _order(r["strategy"]))):
        ref = dp.get(r["cycle"])
        gap = f"{100 * (r['fuel_kg_soc_corrected'] - ref) / ref:+.2f}" if ref else "-"
        rows.append(
            [
                r["set"],
                r["cycle"],
                r["strategy"],
                f"{r['soc_final']:.3f}",
                f"{r['fuel_kg']:.4f}",
                f"{r['cost_usd']:.3f}",
                f"{r['fuel_kg_soc_corrected']:.4f}",
                gap,
                r["constraint_violations"],
                r["fallbacks"],
            ]
        )
    return Table(
        "Table II: results per drive and strategy",
        [
            "set",
            "drive",
            "strategy",
            "SOC_f",
            "fuel kg",
            "cost US$",
            "SOC-corr. fuel kg",
            "vs DP %",
            "violations",
            "fallbacks",
        ],
        rows,
        "cost = 3.954 US$/kg x fuel + 0.169 US$/kWh x E x (1 - SOC_f) (PARAMS.md's reading of the paper); "
        "SOC-corrected fuel prices the SOC change at the fuel it displaces (docs/model.md).",
    )


def headline_table(results: list[dict[str, Any]]) -> Table:
    """Mean SOC-corrected fuel per drive set and strategy, and gaps to DP and NMPC."""
    by: defaultdict[tuple[str, str], dict[str, Any]] = defaultdict(dict)
    for r in results:
        by[(r["set"], r["cycle"])][r["strategy"]] = r
    rows = []
    for drive_set in SET_ORDER:
        cycles = [c for (s, c) in by if s == drive_set]
        if not cycles:
            continue
        strategies = sorted({st for c in cycles for st in by[(drive_set, c)]}, key=_order)
        for st in strategies:
            runs = [by[(drive_set, c)] for c in cycles if st in by[(drive_set, c)]]
            fuel = np.mean([run[st]["fuel_kg_soc_corrected"] for run in runs])
            gaps = {}
            for ref in ("dp", "nmpc", "rule"):
                pairs = [(run[st], run[ref]) for run in runs if ref in run]
                gaps[ref] = f"{np.mean([_gap_pct(a, b) for a, b in pairs]):+.2f}" if pairs else "-"
            rows.append(
                [
                    drive_set,
                    st,
                    len(runs),
                    f"{fuel:.4f}",
                    gaps["dp"],
                    gaps["nmpc"],
                    gaps["rule"],
                    sum(run[st]["constraint_violations"] for run in runs),
                    sum(run[st]["fallbacks"] for run in runs),
                ]
            )
    return Table(
        "Headline: mean SOC-corrected fuel by drive set",
        [
            "set",
            "strategy",
            "drives",
            "fuel kg",
            "vs DP %",
            "vs NMPC %",
            "vs rule %",
            "violations",
            "fallbacks",
        ],
        rows,
    )


def timing_table(results: list[dict[str, Any]], pil: dict[str, Any] | None) -> Table:
    """Table III: decision time per strategy (host), with the PIL target's beside it."""
    rows = []
    for st in sorted({r["strategy"] for r in results}, key=_order):
        runs = [r for r in results if r["strategy"] == st]
        steps = np.array([r["steps"] for r in runs], dtype=float)
        mean = float(np.sum([r["compute_us"]["mean"] * r["steps"] for r in runs]) / steps.sum())
        row = [
            st,
            f"{min(r['compute_us']['min'] for r in runs):.1f}",
            f"{mean:.1f}",
            f"{np.median([r['compute_us']['median'] for r in runs]):.1f}",
            f"{max(r['compute_us']['max'] for r in runs):.1f}",
        ]
        if pil is not None:
            p = pil.get("strategies", {}).get(st)
            row += [f"{p['us_min']:.1f} / {p['us_mean']:.1f} / {p['us_max']:.1f}" if p else "-"]
            row += [f"{p['instructions_mean']:.0f}" if p and p.get("instructions_mean") is not None else "-"]
        rows.append(row)
    header = ["strategy", "min us", "mean us", "median us", "max us"]
    if pil is not None:
        header += [f"PIL {pil.get('target', '')} us min/mean/max", "PIL instructions/step"]
    return Table(
        "Table III: decision time per step",
        header,
        rows,
        "Host: Python, measured by the simulator with perf_counter_ns on a shared 2-core machine.",
    )


def hyperparameter_table(policy: dict[str, Any] | None) -> Table | None:
    """Table I: the network's hyper-parameters as the structure search found them."""
    if policy is None:
        return None
    hp = policy.get("hyperparameters", {})
    rows = [[k, json.dumps(v) if isinstance(v, list | dict) else v] for k, v in hp.items()]
    for key in ("validation_error", "test_error", "horizon"):
        if key in policy:
            rows.append([key, policy[key]])
    return Table("Table I: DNN hyper-parameters", ["hyper-parameter", "value"], rows)


def paper_comparison(results: list[dict[str, Any]]) -> Table:
    def mean_gap(drive_set: str | None, a: str, b: str) -> str:
        by: defaultdict[str, dict[str, float]] = defaultdict(dict)
        for r in results:
            if drive_set is None or r["set"] == drive_set:
                by[r["cycle"]][r["strategy"]] = r["fuel_kg_soc_corrected"]
        gaps = [100 * (v[a] / v[b] - 1) for v in by.values() if a in v and b in v]
        return f"{np.mean(gaps):+.2f}" if gaps else "-"

    rows: list[list[Any]] = [
        ["NMPC fuel vs rule, %", f"-{PAPER['nmpc_vs_rule_fuel_saving_pct']}", mean_gap(None, "nmpc", "rule")],
        [
            "DNN-MPC fuel vs NMPC, trained, %",
            f"{PAPER['dnn_vs_nmpc_fuel_gap_trained_pct']}",
            mean_gap("trained", "dnn", "nmpc"),
        ],
        [
            "DNN-MPC fuel vs NMPC, untrained, %",
            PAPER["dnn_vs_nmpc_fuel_gap_untrained_pct"],
            mean_gap("untrained", "dnn", "nmpc"),
        ],
    ]
    return Table(
        "Beside the paper (a different vehicle and route: shapes, not values)",
        ["figure", "paper", "this run"],
        rows,
        "Paper: its own Hyundai P2 hybrid on a 9.6 km Daegu route; ours: the public stand-in vehicle "
        "and route. Our gaps use SOC-corrected fuel; the paper compares raw fuel at near-equal final SOC.",
    )


def _embed(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    caption = html.escape(path.stem)
    return f"<figure><img src='data:image/png;base64,{data}'/><figcaption>{caption}</figcaption></figure>"


def build_report(
    report_dir: Path,
    results: list[dict[str, Any]],
    traces_dir: Path,
    *,
    extra_figures: list[Path] | None = None,
    policy: dict[str, Any] | None = None,
    pil: dict[str, Any] | None = None,
    run_info: dict[str, Any] | None = None,
) -> Path:
    """Write ``index.html`` and ``report.md`` (and the PNGs) into ``report_dir``."""
    report_dir.mkdir(parents=True, exist_ok=True)
    vehicle = Vehicle.default()
    pngs: list[Path] = []
    for source in extra_figures or []:
        if source.exists():
            target = report_dir / source.name
            shutil.copyfile(source, target)
            pngs.append(target)

    def load(cycle: str, strategy: str) -> pd.DataFrame | None:
        path = traces_dir / f"{cycle}__{strategy}.parquet"
        return pd.read_parquet(path) if path.exists() else None

    for drive_set, label in (("trained", "trained"), ("untrained", "untrained")):
        cycles = sorted({r["cycle"] for r in results if r["set"] == drive_set})
        if not cycles:
            continue
        cycle = cycles[0]
        strategies = sorted({r["strategy"] for r in results if r["cycle"] == cycle}, key=_order)
        traces = {st: t for st in strategies if (t := load(cycle, st)) is not None}
        if traces:
            path = report_dir / f"fig_drive_{label}.png"
            figures.drive_detail(traces, f"{cycle} ({label})", path)
            pngs.append(path)
            pick = {st: traces[st] for st in ("rule", "nmpc", "dnn") if st in traces}
            if pick:
                path = report_dir / f"fig_engine_points_{label}.png"
                figures.engine_operating_points(pick, vehicle, f"Engine operating points, {cycle}", path)
                pngs.append(path)

    rates: dict[tuple[str, str], np.ndarray] = {}
    for r in results:
        if r["set"] not in ("trained", "untrained"):
            continue
        t = load(r["cycle"], r["strategy"])
        if t is None:
            continue
        on = t["fuel_rate_gps"].to_numpy()[t["demand_torque_nm"].to_numpy() > 0]
        key = (r["set"], r["strategy"])
        rates[key] = np.concatenate([rates.get(key, np.empty(0)), on])
    if rates:
        path = report_dir / "fig_fuel_rate_boxplot.png"
        figures.fuel_rate_boxplot(rates, path)
        pngs.append(path)

    tables = [t for t in (hyperparameter_table(policy),) if t is not None]
    tables += [
        headline_table(results),
        results_table(results),
        timing_table(results, pil),
        paper_comparison(results),
    ]

    title = "hevmpc study report"
    info = run_info or {}
    md = [f"# {title}", ""]
    md += [f"- {k}: {v}" for k, v in info.items()] + [""]
    md += [t.markdown() for t in tables]
    md += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in pngs]
    (report_dir / "report.md").write_text("\n".join(md) + "\n")

    css = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;"
        "font-size:13px;text-align:right}th{background:#f0f0f0}img{max-width:100%}.note{font-size:12px;color:#555}"
    )
    info_html = "".join(f"<li>{html.escape(str(k))}: {html.escape(str(v))}</li>" for k, v in info.items())
    body = "".join(t.html() for t in tables) + "<h2>Figures</h2>" + "".join(_embed(p) for p in pngs)
    page = (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{title}</title><style>{css}</style></head>"
        f"<body><h1>{title}</h1><ul>{info_html}</ul>{body}</body></html>\n"
    )
    index = report_dir / "index.html"
    index.write_text(page)
    return index
