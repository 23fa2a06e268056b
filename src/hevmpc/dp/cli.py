"""``hevmpc dp``: the DP optimum of a cycle, its replay, the equivalence factor and the figures."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def dp_command(
    cycle: Annotated[str, typer.Option("--cycle", help="Built-in cycle name or cycle CSV file.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (written whole or not at all).")],
    soc0: Annotated[
        float | None,
        typer.Option(
            "--soc0", help="Initial SOC, also the final target unless --soc-final (default SOC_ref)."
        ),
    ] = None,
    soc_final: Annotated[
        float | None,
        typer.Option("--soc-final", help="Hold the final SOC at this value (hard), independently of --soc0."),
    ] = None,
    vehicle: Annotated[
        str | None,
        typer.Option("--vehicle", help="Built-in vehicle name (hevmpc vehicle list) or vehicle file (TOML)."),
    ] = None,
    model: Annotated[
        str | None,
        typer.Option("--model", help="plant (component maps, the simulator's physics) or control (Eq. 2)."),
    ] = None,
    soc_points: Annotated[int | None, typer.Option("--soc-points", help="SOC grid points.")] = None,
    split_points: Annotated[int | None, typer.Option("--split-points", help="Split grid points.")] = None,
    final_soc: Annotated[
        str | None, typer.Option("--final-soc", help="Final-SOC condition: penalty or hard.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="Print nothing on success.")] = False,
) -> None:
    """Dynamic-programming optimum of a cycle; writes summary.json, trace.csv, lambda.json,
    lambda_fits.json, costtogo.npz and figures."""
    from hevmpc.cycles.registry import resolve_cycle
    from hevmpc.dp.settings import default_dp_settings, with_overrides
    from hevmpc.dp.study import run_dp
    from hevmpc.errors import InputError
    from hevmpc.outputs import atomic_output_dir, check_output_dir
    from hevmpc.vehicle.registry import resolve_vehicle

    check_output_dir(out, force=force)
    if soc_final is not None:
        if final_soc not in (None, "hard"):
            raise InputError(
                f"--soc-final holds the final SOC hard: it cannot go with --final-soc {final_soc}"
            )
        final_soc = "hard"
    settings = with_overrides(
        default_dp_settings(),
        model=model,
        soc_points=soc_points,
        split_points=split_points,
        final_soc_method=final_soc,
    )
    veh = resolve_vehicle(vehicle)
    drive = resolve_cycle(cycle, sample_time_s=veh.sample_time_s)
    run = run_dp(veh, drive, soc0=soc0, soc_target=soc_final, settings=settings)
    with atomic_output_dir(out, force=force) as tmp:
        run.save(tmp)
    if not quiet:
        s = run.summary()
        lam = s["lambda"]
        typer.echo(
            f"dp on {s['cycle']}: {s['dp_fuel_kg']:.4f} kg fuel (replay {s['fuel_kg']:.4f} kg), "
            f"SOC {s['soc_initial']:.3f} -> {s['soc_final']:.3f}, "
            f"lambda {lam['form']} {lam['lambda0']:.1f} g/SOC at {lam['soc_ref']:.2f} "
            f"(rms {lam['residual_rms']:.3g}), {s['dp_solve_s']:.2f} s -> {out}"
        )
