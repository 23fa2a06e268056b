"""`hevmpc train`: fit the DNN-MPC to an NMPC dataset and write POLICY_DIR."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer


@contextmanager
def _progress_bar(total: int, enabled: bool) -> Iterator[Callable[[int], None] | None]:
    """A rich bar with rate and remaining time when enabled; otherwise nothing."""
    if not enabled:
        yield None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task) -> Text:  # type: ignore[no-untyped-def]
            speed = task.finished_speed or task.speed
            return Text(f"{speed:.1f} epochs/s" if speed else "-- epochs/s")

    columns = (TextColumn("training"), BarColumn(), MofNCompleteColumn(), RateColumn(), TimeRemainingColumn())
    with Progress(*columns, transient=True) as progress:
        task = progress.add_task("train", total=total)
        yield lambda n: progress.advance(task, n)


def train_command(
    data: Annotated[Path, typer.Option("--data", help="Dataset folder (dataset.json and *.parquet).")],
    out: Annotated[Path, typer.Option("--out", help="Policy folder to write (whole or not at all).")],
    config: Annotated[
        Path | None, typer.Option("--config", help="Training settings (TOML), merged over the defaults.")
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small budget: few epochs and structures.")] = False,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the split and the weights.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output folder.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar, nothing printed.")] = False,
) -> None:
    """Train the network that imitates the NMPC (paper Section III); write POLICY_DIR."""
    from hevmpc.errors import InputError
    from hevmpc.learn.config import load_train_config
    from hevmpc.learn.dataset import load_dataset
    from hevmpc.learn.train import train_policy, training_budget, write_policy
    from hevmpc.outputs import atomic_output_dir, check_output_dir

    check_output_dir(out, force=force)
    settings = load_train_config(config)
    if quick:
        settings = settings.quick_variant()
    if seed is not None:
        if seed < 0:
            raise InputError(f"--seed {seed}: must be non-negative")
        settings = settings.with_seed(seed)
    dataset = load_dataset(data)
    with _progress_bar(training_budget(settings), sys.stdout.isatty() and not quiet) as advance:
        result = train_policy(dataset, settings, on_epoch=advance)
    with atomic_output_dir(out, force=force) as tmp:
        write_policy(tmp, dataset, settings, result)
    if not quiet:
        e = result.errors
        typer.echo(
            f"trained {result.network.hidden_layers} on {dataset.n_samples} samples "
            f"({len(dataset.drives)} drives): validation MSE {e['validation_mse']:.3g}, "
            f"test MSE {e['test_mse']:.3g} (mean predictor {e['test_mse_mean_predictor']:.3g}) -> {out}"
        )
