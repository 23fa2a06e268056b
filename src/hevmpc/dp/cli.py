"""`hevmpc dp`: placeholder until the DP lands (the DP issue replaces this module)."""

from __future__ import annotations

import typer


def dp_command(
    cycle: str = typer.Option(..., "--cycle", help="Built-in cycle name or cycle CSV file."),
) -> None:
    """Dynamic-programming optimum of a cycle (not yet available)."""
    raise typer.Exit(code=1)
