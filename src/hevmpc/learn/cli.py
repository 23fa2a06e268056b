"""`hevmpc train`: fit the DNN-MPC to an NMPC dataset and write POLICY_DIR."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer


def train_command(
    data: Annotated[Path, typer.Option("--data", help="Dataset folder (dataset.json and *.parquet).")],
    out: Annotated[Path, typer.Option("--out", help="Policy folder to write (whole or not at all).")],
    config: Annotated[
        Path | None, typer.Option("--config", help="Training settings (TOML), merged over the defaults.")
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small budget: few epochs and structures.")] = False,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the split and the weights.")] = None,
    features: Annotated[
        str | None,
        typer.Option(
            "--features",
            help="Network inputs: paper (SOC, previewed accelerations), all, or comma-separated names.",
        ),
    ] = None,
    dagger: Annotated[
        int | None,
        typer.Option(
            "--dagger",
            help="DAgger rounds K after the first training (default: the settings' dagger.rounds, 1, "
            "when --drives is given, else 0): roll the network out on --drives, label its states "
            "with the NMPC, aggregate, retrain.",
        ),
    ] = None,
    drives: Annotated[
        Path | None,
        typer.Option(
            "--drives",
            help="DAgger's drives: a folder of hevmpc route drives (its trained drives) or of cycle CSVs.",
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar, nothing printed.")] = False,
) -> None:
    """Train the network that imitates the NMPC (paper Section III); write POLICY_DIR."""
    from hevmpc.learn.train import train_policy

    meta = train_policy(
        data,
        out,
        config=config,
        quick=quick,
        seed=seed,
        features=features,
        force=force,
        progress=sys.stdout.isatty() and not quiet,
        dagger=dagger,
        drives=drives,
        log=None if quiet else typer.echo,
    )
    if not quiet:
        e = meta["errors"]
        typer.echo(
            f"trained {meta['hidden_layers']} on {meta['training_data']['samples']} samples "
            f"({sum(len(v) for v in meta['training_data']['drives'].values())} drives): "
            f"validation MSE {e['validation_mse']:.3g}, test MSE {e['test_mse']:.3g} "
            f"(mean predictor {e['test_mse_mean_predictor']:.3g}) -> {out}"
        )
        rounds = meta.get("dagger") or {}
        for r in rounds.get("per_round", []):
            typer.echo(
                f"  DAgger round {r['round']}: closed loop vs NMPC fuel {r['fuel_gap_pct']:+.3f} % "
                f"(SOC-corrected {r['fuel_gap_soc_corrected_pct']:+.3f} %"
                + (
                    f", vs DP eq. {r['vs_dp_eq_gap_points']:+.3f} points"
                    if "vs_dp_eq_gap_points" in r
                    else ""
                )
                + f"), {r['samples']} samples"
                + (
                    " (kept)"
                    if rounds.get("keep") == "best" and r["round"] == rounds.get("kept_round")
                    else ""
                )
            )
