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
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from hevmpc.reports import figures
from hevmpc.vehicle.vehicle import Vehicle

SET_ORDER = ("trained", "untrained", "standard")
STRATEGY_ORDER = ("rule", "ecms", "aecms", "nmpc", "dnn", "dp")
# The paper's own figures (PARAMS.md), for the comparison section: its vehicle and route.
PAPER = {
    "route_km": 9.6,
    "nmpc_vs_rule_fuel_saving_pct": 4.76,
    "dnn_vs_nmpc_fuel_gap_trained_pct": 0.3,
    "dnn_vs_nmpc_fuel_gap_untrained_pct": "0.5-4.2",
    "pil_ms": {"rule": (0.053, 0.055, 0.062), "nmpc": (14.80, 18.32, 178.67), "dnn": (0.063, 0.068, 0.072)},
}
CAPTIONS = {
    "drives": "The route's drives: speed against distance, trained and untrained conditions.",
    "costtogo": "Paper Fig. 3a: the DP cost-to-go J_k(SOC) on the averaged trained drive.",
    "lambda": "Paper Fig. 3b: dJ/dSOC averaged over time (Eq. 6) and its fits (Eq. 7), the paper's "
    "recipe; the NMPC's lambda is the co-state along the trained drives' optima (the 'NMPC lambda' line).",
    "error_histogram": "The network's error on the test drives' samples, against the NMPC's sequences.",
    "learning_curves": "Training and validation error by epoch of the chosen network.",
    "structure_search": "The paper's structure search: validation error of each structure and training.",
    "fig_drive_trained": "A trained drive: speed, SOC, cumulative fuel and split of every strategy.",
    "fig_drive_untrained": "An untrained drive: speed, SOC, cumulative fuel and split of every strategy.",
    "fig_engine_points_trained": "Engine operating points on the fuel-rate map, trained drive.",
    "fig_engine_points_untrained": "Engine operating points on the fuel-rate map, untrained drive.",
    "fig_fuel_rate_boxplot": "Paper Fig. 9: fuel rate while driving, by drive set and strategy.",
    "fig_fuel_vs_soc_trained": "Fuel against final SOC on a trained drive: the line is the DP held to "
    "each final SOC, the points are the runs (o: the study's strategies, x: ablations). A point's "
    "height above the line at its own SOC is its fair gap; a point below it would be a bug.",
    "fig_fuel_vs_soc_untrained": "Fuel against final SOC on an untrained drive (as above).",
    "fig_forecast_rmse": "Forecast quality: speed RMSE by horizon step of each forecaster of the preview, "
    "pooled over the trained and untrained drives and the standard cycles (j = 0 is exact).",
}


def main_runs(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The study's own run of each strategy (ablation variants left out)."""
    return [r for r in results if not r.get("variant")]


def _label(r: dict[str, Any]) -> str:
    return str(r.get("label") or r["strategy"])


def _gap(r: dict[str, Any]) -> float | None:
    value = r.get("vs_dp_eq_pct")
    return None if value is None else float(value)


def _fmt(value: float | None, spec: str = "+.2f") -> str:
    return "-" if value is None or not np.isfinite(value) else format(value, spec)


def _order(strategy: str) -> int:
    return STRATEGY_ORDER.index(strategy) if strategy in STRATEGY_ORDER else len(STRATEGY_ORDER)


def _label_order(label: str) -> tuple[int, str]:
    return (_order(label.split(" ")[0]), label)


class Table:
    """A titled table of the report, with an optional note, written as Markdown or as HTML."""

    def __init__(self, title: str, header: list[str], rows: list[list[Any]], note: str = "") -> None:
        self.title, self.header, self.rows, self.note = title, header, rows, note

    def markdown(self) -> str:
        """The table as Markdown: a ``###`` title, the rows, the note below."""
        lines = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |"]
        lines.append("| " + " | ".join("---" for _ in self.header) + " |")
        lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in self.rows]
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def html(self) -> str:
        """The table as HTML with every cell escaped: an ``h3`` title, the table, the note below."""
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = "".join(
            "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in self.rows
        )
        note = f"<p class='note'>{html.escape(self.note)}</p>" if self.note else ""
        return f"<h3>{html.escape(self.title)}</h3><table><tr>{head}</tr>{body}</table>{note}"


def _soc_corrected_gap(r: dict[str, Any], dp: dict[str, Any] | None) -> str:
    if dp is None:
        return "-"
    return f"{100 * (r['fuel_kg_soc_corrected'] / dp['fuel_kg_soc_corrected'] - 1):+.2f}"


def results_table(results: list[dict[str, Any]]) -> Table:
    """Table II: per drive and strategy, ranked by the gap to the DP at the run's own final SOC."""
    runs = main_runs(results)
    dp = {r["cycle"]: r for r in runs if r["strategy"] == "dp"}
    rows = []
    for r in sorted(
        runs, key=lambda r: (SET_ORDER.index(r["set"]), r["cycle"], _gap(r) if _gap(r) is not None else 1e9)
    ):
        rows.append(
            [
                r["set"],
                r["cycle"],
                r["strategy"],
                f"{r['fuel_kg']:.4f}",
                _fmt(_gap(r), "+.3f"),
                f"{r['soc_final']:.3f}",
                _fmt(r.get("nec_pct")),
                "yes" if r.get("charge_sustaining") else "no",
                f"{r['fuel_kg_soc_corrected']:.4f}",
                _soc_corrected_gap(r, dp.get(r["cycle"])),
                f"{r['cost_usd']:.3f}",
                r["constraint_violations"],
                r["fallbacks"],
            ]
        )
    return Table(
        "Table II: every run, ranked by fuel against the DP at its own final SOC",
        [
            "set",
            "drive",
            "strategy",
            "fuel kg",
            "vs DP eq. %",
            "SOC_f",
            "NEC %",
            "J1711 CS",
            "SOC-corr. fuel kg",
            "SOC-corr. vs DP %",
            "cost US$",
            "violations",
            "fallbacks",
        ],
        rows,
        "vs DP eq.: 100 x (fuel / fuel of the DP from the same SOC with its final SOC held at this run's, "
        "- 1); no run can be below it by more than the DP's grid error (0.025 %, docs/dp.md). NEC: SAE J1711 "
        "net energy change in % of the fuel energy; CS = |NEC| <= 1 %. The SOC-corrected columns price the "
        "SOC change at a fixed rate (docs/model.md); that rate over-credits charge by about 16 % against the "
        "DP's own marginal cost, so they are secondary. cost = 3.954 US$/kg x fuel + 0.169 US$/kWh x E x "
        "(1 - SOC_f) (PARAMS.md).",
    )


def _by_set(results: list[dict[str, Any]]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for r in results:
        out.setdefault(r["set"], {}).setdefault(_label(r), []).append(r)
    return out


def _summary_row(drive_set: str, label: str, runs: list[dict[str, Any]]) -> list[Any]:
    gaps = [g for r in runs if (g := _gap(r)) is not None]
    necs = [r["nec_pct"] for r in runs if r.get("nec_pct") is not None]
    return [
        drive_set,
        label,
        len(runs),
        _fmt(float(np.mean(gaps)) if gaps else None, "+.3f"),
        _fmt(float(np.max(gaps)) if gaps else None, "+.3f"),
        f"{min(necs):+.2f} .. {max(necs):+.2f}" if necs else "-",
        f"{sum(bool(r.get('charge_sustaining')) for r in runs)}/{len(runs)}",
        f"{np.mean([r['fuel_kg'] for r in runs]):.4f}",
        f"{np.mean([r['soc_final'] for r in runs]):.3f}",
        sum(r["constraint_violations"] for r in runs),
        sum(r["fallbacks"] for r in runs),
    ]


_SUMMARY_HEADER = [
    "set",
    "strategy",
    "runs",
    "vs DP eq. % (mean)",
    "vs DP eq. % (max)",
    "NEC % range",
    "J1711 CS",
    "fuel kg (mean)",
    "SOC_f (mean)",
    "violations",
    "fallbacks",
]


def headline_table(results: list[dict[str, Any]]) -> Table:
    """Per drive set, the strategies ranked by their mean gap to the DP at equal final SOC."""
    rows = []
    for drive_set, by_label in sorted(
        _by_set(main_runs(results)).items(), key=lambda x: SET_ORDER.index(x[0])
    ):
        ranked = sorted(by_label.items(), key=lambda x: np.mean([_gap(r) or 0.0 for r in x[1]]))
        rows += [_summary_row(drive_set, label, runs) for label, runs in ranked]
    return Table(
        "Headline: fuel against the DP held to each run's own final SOC",
        _SUMMARY_HEADER,
        rows,
        "Ranked by the mean gap per drive set. J1711 CS: runs whose net energy change is within 1 % of the "
        "fuel energy. The DP row is the charge-sustaining DP (penalty final condition) against the hard one "
        "at its own final SOC: its gap is the two final conditions' difference, within the grid error.",
    )


def ablation_table(results: list[dict[str, Any]]) -> Table | None:
    """The NMPC's horizon, model and lambda, and the DNN's training seed, against the DP."""
    labelled = {(r["set"], _label(r)) for r in results if r.get("variant")}
    if not labelled:
        return None
    families = {label.split(" ")[0] for _, label in labelled}
    rows: list[list[Any]] = []
    by_set = _by_set([r for r in results if r["strategy"] in families])
    for drive_set, by_label in sorted(by_set.items(), key=lambda x: SET_ORDER.index(x[0])):
        rows += [
            _summary_row(drive_set, label, by_label[label]) for label in sorted(by_label, key=_label_order)
        ]
        dnn = [label for label in by_label if label.split(" ")[0] == "dnn"]
        if len(dnn) > 1:
            means = [np.mean([_gap(r) or 0.0 for r in by_label[label]]) for label in dnn]
            rows.append(
                [drive_set, f"dnn over {len(dnn)} seeds", "", f"{np.mean(means):+.3f} +- {np.std(means):.3f}"]
                + [""] * (len(_SUMMARY_HEADER) - 4)
            )
    return Table(
        "Ablations: preview, prediction model, lambda and training seed",
        _SUMMARY_HEADER,
        rows,
        "nmpc: the study's NMPC (N = 10, smooth model, co-state lambda); N=k: the same at horizon k; "
        "polynomial: the paper's Eq. 2 prediction model; paper lambda: the paper's Eq. 7 fit on the averaged "
        "drive. dnn seed S: the network of training seed S on the chosen structure (mean +- standard "
        "deviation over seeds; dnn is [train] seed's, or with [train] choose_seed the best seed's by its "
        "rollouts on the trained drives).",
    )


PREVIEW_STRATEGIES = ("nmpc", "dnn")
"""The strategies the preview table shows on each forecast (the study's preview stage runs them)."""
TRAINED_ON_FORECAST = "trained on it"
"""The end of a preview run's variant whose DNN was trained on that forecast's data (``[preview]
dnn_trained_on``): its own rows, ``KIND, trained on it``."""
NO_PREVIEW_STRATEGY = "aecms"
"""The strategy set beside them: it reads no preview, so no forecast changes it."""
_PREVIEW_HEADER = [
    "set",
    "strategy",
    "preview",
    "runs",
    "vs DP eq. % (mean)",
    "vs perfect, pp (mean)",
    "vs perfect, pp (max)",
    "J1711 CS",
    "SOC_f (mean)",
    "violations",
    "fallbacks",
]


def _preview_row(
    drive_set: str,
    strategy: str,
    preview: str,
    runs: list[dict[str, Any]],
    perfect: dict[str, float | None],
    rmse: float | None,
) -> list[Any]:
    gaps = [g for r in runs if (g := _gap(r)) is not None]
    # each run against the perfect preview's run of the same strategy on the same drive
    diffs = [g - p for r in runs if (g := _gap(r)) is not None and (p := perfect.get(r["cycle"])) is not None]
    return [
        drive_set,
        strategy,
        preview,
        len(runs),
        _fmt(float(np.mean(gaps)) if gaps else None, "+.3f"),
        _fmt(float(np.mean(diffs)) if diffs else None, "+.3f"),
        _fmt(float(np.max(diffs)) if diffs else None, "+.3f"),
        f"{sum(bool(r.get('charge_sustaining')) for r in runs)}/{len(runs)}",
        f"{np.mean([r['soc_final'] for r in runs]):.3f}",
        sum(r["constraint_violations"] for r in runs),
        sum(r["fallbacks"] for r in runs),
        _fmt(rmse, ".2f"),
    ]


def preview_table(
    results: list[dict[str, Any]],
    preview_results: list[dict[str, Any]],
    rmse: dict[str, Any] | None = None,
) -> Table | None:
    """The NMPC and the DNN on each forecast of the preview (the preview stage's runs) beside
    their perfect preview (the study's own runs) and the A-ECMS, per drive set: the mean gap to
    the DP held to each run's final SOC, its difference to the perfect preview's on the same
    drive in points, J1711, violations and fallbacks, and the forecast's speed RMSE at the
    horizon's last step (``rmse``: the preview stage's ``rmse.json``)."""
    if not preview_results:
        return None
    mains = main_runs(results)
    horizon = int(rmse["horizon"]) if rmse else None
    by_kind = rmse.get("rmse_mps", {}) if rmse else {}

    def label(run: dict[str, Any]) -> str:
        trained = str(run.get("variant", "")).endswith(TRAINED_ON_FORECAST)
        return f"{run['preview']}, {TRAINED_ON_FORECAST}" if trained else str(run["preview"])

    kinds = list(dict.fromkeys(label(r) for r in preview_results))
    rows: list[list[Any]] = []
    for drive_set in SET_ORDER:
        for strategy in PREVIEW_STRATEGIES:
            own = [r for r in mains if r["set"] == drive_set and r["strategy"] == strategy]
            perfect = {r["cycle"]: _gap(r) for r in own}
            forecast = [r for r in preview_results if r["set"] == drive_set and r["strategy"] == strategy]
            if not forecast:
                continue
            if own:
                rows.append(_preview_row(drive_set, strategy, "perfect", own, perfect, 0.0))
            for kind in kinds:
                runs = [r for r in forecast if label(r) == kind]
                values = by_kind.get(drive_set, {}).get(kind.split(",")[0])
                if runs:
                    rmse_last = float(values[-1]) if values else None
                    rows.append(_preview_row(drive_set, strategy, kind, runs, perfect, rmse_last))
        beside = [r for r in mains if r["set"] == drive_set and r["strategy"] == NO_PREVIEW_STRATEGY]
        if beside and any(row[0] == drive_set for row in rows):
            row = _preview_row(drive_set, NO_PREVIEW_STRATEGY, "none (reads no preview)", beside, {}, None)
            rows.append(row)
    step = f"j={horizon - 1}" if horizon else "last step"
    return Table(
        "Preview: the NMPC and the DNN on a forecast instead of the true future",
        [*_PREVIEW_HEADER, f"speed RMSE m/s ({step})"],
        rows,
        "perfect: the study's own runs (the cycle's true next N steps, the paper's Eq. 4); the others: a "
        "causal forecast of the preview from the speeds seen so far (docs/preview.md; markov, nn and decay "
        "fitted on the study's trained drives), the plant driving the true cycle. vs perfect: the run's gap "
        "to the DP at its own final SOC minus the perfect-preview run's on the same drive, in percentage "
        "points. The A-ECMS reads no preview: the same runs under any forecast. Speed RMSE: the forecast's, "
        "pooled over the set's steps, at the horizon's last step. 'KIND, trained on it': the DNN trained on "
        "data the NMPC collected with that forecast (the study's collection and training otherwise), run "
        "with it; the other DNN rows are the study's network, trained on the perfect preview.",
    )


def forecast_rmse_table(rmse: dict[str, Any]) -> Table:
    """The forecasts' speed RMSE by horizon step on each drive set (the preview stage's
    ``rmse.json``; the figure's numbers)."""
    horizon = int(rmse["horizon"])
    rows = [
        [drive_set, kind, *(f"{x:.2f}" for x in values[1:])]
        for drive_set, by_kind in rmse["rmse_mps"].items()
        for kind, values in by_kind.items()
    ]
    return Table(
        "Forecast quality: speed RMSE (m/s) by horizon step",
        ["set", "forecaster", *(f"j={j}" for j in range(1, horizon))],
        rows,
        "Pooled over each set's steps; j = 0 (the current step) is exact. The fitted forecasters are "
        "fitted on the trained drives: in-sample there.",
    )


def timing_table(results: list[dict[str, Any]], pil: dict[str, Any] | None) -> Table:
    """Table III: decision time per strategy (host), with the PIL target's beside it."""
    rows = []
    runs_all = main_runs(results)
    for st in sorted({r["strategy"] for r in runs_all}, key=_order):
        runs = [r for r in runs_all if r["strategy"] == st]
        steps = np.array([r["steps"] for r in runs], dtype=float)
        mean = float(np.sum([r["compute_us"]["mean"] * r["steps"] for r in runs]) / steps.sum())
        row = [
            st,
            f"{min(r['compute_us']['min'] for r in runs):.1f}",
            f"{mean:.1f}",
            f"{np.median([r['compute_us']['median'] for r in runs]):.1f}",
            f"{max(r['compute_us']['p99'] for r in runs):.1f}",
            f"{max(r['compute_us']['max'] for r in runs):.1f}",
        ]
        if pil is not None:
            p = pil.get("strategies", {}).get(st)
            row += [f"{p['us_min']:.1f} / {p['us_mean']:.1f} / {p['us_max']:.1f}" if p else "-"]
            row += [f"{p['instructions_mean']:.0f}" if p and p.get("instructions_mean") is not None else "-"]
        rows.append(row)
    header = ["strategy", "min us", "mean us", "median us", "p99 us (worst run)", "max us"]
    if pil is not None:
        header += [f"PIL {pil.get('target', '')} us min / mean / max", "PIL instructions / step"]
    return Table(
        "Table III: decision time per step",
        header,
        rows,
        "Host: Python, measured by the simulator with perf_counter_ns on a shared 2-core machine; p99 is "
        "the largest of the runs' 99th percentiles (a single scheduler stall shows in max, not in p99).",
    )


def operations_table(by_operation: dict[str, list[dict[str, Any]]]) -> Table:
    """Two studies side by side (paper and full operation: ``tools/compare_operations.py``): per
    drive set and strategy, the mean gap to the DP at equal final SOC, the mean fuel, engine starts
    per km and the median decision time of each study's own runs."""
    rows: list[list[Any]] = []
    mains = {op: main_runs(results) for op, results in by_operation.items()}
    strategies = sorted({r["strategy"] for runs in mains.values() for r in runs}, key=_order)
    for drive_set in SET_ORDER:
        for st in strategies:
            row: list[Any] = [drive_set, st]
            for runs_all in mains.values():
                runs = [r for r in runs_all if r["set"] == drive_set and r["strategy"] == st]
                if not runs:
                    row += ["-"] * 4
                    continue
                gaps = [g for g in (_gap(r) for r in runs) if g is not None]
                row += [
                    _fmt(float(np.mean(gaps)) if gaps else None, "+.2f"),
                    f"{np.mean([r['fuel_kg'] for r in runs]):.4f}",
                    f"{np.mean([r['engine_starts_per_km'] for r in runs]):.2f}",
                    f"{np.median([r['compute_us']['median'] for r in runs]):.1f}",
                ]
            if any(c != "-" for c in row[2:]):
                rows.append(row)
    columns = ("vs DP eq. %", "fuel kg", "starts/km", "median us")
    header = ["set", "strategy", *(f"{op}: {c}" for op in by_operation for c in columns)]
    return Table(
        "Paper and full operation side by side",
        header,
        rows,
        "Each operation against its own DP (paper: SOC only; full: SOC x engine state) held to each run's "
        "final SOC; means over the drive set's runs, decision time the median of the runs' medians (host).",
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


def _mean_gap(results: list[dict[str, Any]], drive_set: str | None, label: str) -> float | None:
    gaps = [
        g
        for r in results
        if (drive_set is None or r["set"] == drive_set) and _label(r) == label and (g := _gap(r)) is not None
    ]
    return float(np.mean(gaps)) if gaps else None


def paper_comparison(results: list[dict[str, Any]]) -> Table:
    """The paper's headline fuel differences beside this run's (differences of mean gaps to the DP)."""

    def diff(drive_set: str | None, a: str, b: str) -> str:
        ga, gb = _mean_gap(results, drive_set, a), _mean_gap(results, drive_set, b)
        return _fmt(ga - gb if ga is not None and gb is not None else None)

    rows: list[list[Any]] = [
        [
            "NMPC fuel vs rule, % points",
            f"-{PAPER['nmpc_vs_rule_fuel_saving_pct']}",
            diff(None, "nmpc", "rule"),
        ],
        [
            "DNN-MPC fuel vs NMPC, trained, % points",
            f"{PAPER['dnn_vs_nmpc_fuel_gap_trained_pct']}",
            diff("trained", "dnn", "nmpc"),
        ],
        [
            "DNN-MPC fuel vs NMPC, untrained, % points",
            PAPER["dnn_vs_nmpc_fuel_gap_untrained_pct"],
            diff("untrained", "dnn", "nmpc"),
        ],
    ]
    return Table(
        "Beside the paper (a different vehicle and route: shapes, not values)",
        ["figure", "paper", "this run"],
        rows,
        "Paper: its own Hyundai P2 hybrid on a 9.6 km Daegu route; ours: the public stand-in vehicle and "
        "route. Ours: differences of the mean gaps to the DP at each run's own final SOC; the paper compares "
        "raw fuel at near-equal final SOC.",
    )


def opening(results: list[dict[str, Any]], quick: bool) -> str:
    """The report's first paragraph: what is compared, on what, and the main findings in numbers."""
    runs = main_runs(results)
    sets = _by_set(runs)
    counts = {s: len({r["cycle"] for r in runs if r["set"] == s}) for s in sets}
    strategies = sorted({r["strategy"] for r in runs}, key=_order)
    soc0 = sorted({round(r["soc_initial"], 3) for r in runs})
    parts = [
        f"{', '.join(strategies)} on {counts.get('trained', 0)} trained and {counts.get('untrained', 0)} "
        f"untrained drives of the route and {counts.get('standard', 0)} standard cycles, from SOC "
        f"{', '.join(str(x) for x in soc0)}. Every run is judged against the DP on the same drive held to "
        "the run's own final SOC (vs DP eq.), and for charge sustenance by SAE J1711 (|NEC| <= 1 %)."
    ]
    for drive_set in ("trained", "untrained", "standard"):
        if drive_set not in sets:
            continue
        ranked = sorted(
            (
                (label, g)
                for label in sets[drive_set]
                if label != "dp" and (g := _mean_gap(runs, drive_set, label)) is not None
            ),
            key=lambda x: x[1],
        )
        held = ", ".join(
            f"{label} {sum(bool(r.get('charge_sustaining')) for r in sets[drive_set][label])}"
            f"/{len(sets[drive_set][label])}"
            for label, _ in ranked
        )
        gaps = ", ".join(f"{label} {g:+.3f} %" for label, g in ranked)
        parts.append(f"{drive_set.capitalize()}: {gaps} above the DP; charge-sustaining runs: {held}.")
    n1, n10 = _mean_gap(results, None, "nmpc N=1"), _mean_gap(results, None, "nmpc")
    if n1 is not None and n10 is not None:
        parts.append(
            f"Preview: over all drives the NMPC is {n1:+.3f} % above the DP at N = 1, {n10:+.3f} % at N = 10."
        )
    text = " ".join(parts)
    if quick:
        text = (
            "QUICK RUN (--quick: few drives, coarse DP grid, small training budget): not for citing. " + text
        )
    return text


def _embed(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    caption = html.escape(CAPTIONS.get(path.stem, path.stem))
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
    fronts: dict[str, tuple[str, np.ndarray, np.ndarray]] | None = None,
    quick: bool = False,
    vehicle: Vehicle | None = None,
    preview_results: list[dict[str, Any]] | None = None,
    preview_rmse: dict[str, Any] | None = None,
) -> Path:
    """Write ``index.html`` and ``report.md`` (and the PNGs) into ``report_dir``. ``fronts`` maps
    a drive set to (drive, final SOCs, DP fuel kg at each) for the fuel-against-final-SOC figure;
    ``preview_results`` and ``preview_rmse`` are the preview stage's runs and forecast RMSE
    (``preview_table``, ``forecast_rmse_table``, the forecast-quality figure)."""
    report_dir.mkdir(parents=True, exist_ok=True)
    all_results = results
    results = main_runs(results)
    vehicle = vehicle or Vehicle.default()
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

    soc_figures = []
    for drive_set, (cycle, front_soc, front_fuel) in (fronts or {}).items():
        points = [(_label(r), r["soc_final"], r["fuel_kg"]) for r in all_results if r["cycle"] == cycle]
        path = report_dir / f"fig_fuel_vs_soc_{drive_set}.png"
        figures.fuel_vs_final_soc(
            front_soc, front_fuel, points, f"{cycle} ({drive_set}): fuel against final SOC", path
        )
        soc_figures.append(path)
    pngs = soc_figures + pngs
    if preview_rmse and preview_rmse.get("rmse_mps"):
        path = report_dir / "fig_forecast_rmse.png"
        figures.forecast_rmse(
            preview_rmse["rmse_mps"], f"Forecast quality (N = {preview_rmse['horizon']})", path
        )
        pngs.append(path)

    tables = [
        headline_table(all_results),
        *[t for t in (ablation_table(all_results),) if t is not None],
        *[t for t in (preview_table(all_results, preview_results or [], preview_rmse),) if t is not None],
        *([forecast_rmse_table(preview_rmse)] if preview_rmse and preview_rmse.get("rmse_mps") else []),
        results_table(all_results),
        timing_table(all_results, pil),
        paper_comparison(all_results),
        *[t for t in (hyperparameter_table(policy),) if t is not None],
    ]

    title = "hevmpc study report" + (" (QUICK RUN)" if quick else "")
    info = run_info or {}
    summary = opening(all_results, quick)
    md = [f"# {title}", "", summary, ""]
    md += [f"- {k}: {v}" for k, v in info.items()] + [""]
    md += [t.markdown() for t in tables]
    md += ["## Figures", ""] + [f"![{CAPTIONS.get(p.stem, p.stem)}]({p.name})" for p in pngs]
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
        f"<body><h1>{title}</h1><p>{html.escape(summary)}</p><ul>{info_html}</ul>{body}</body></html>\n"
    )
    index = report_dir / "index.html"
    index.write_text(page)
    return index
