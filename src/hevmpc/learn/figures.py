"""Training figures like the paper's Fig. 6: error histogram and learning curves (Agg PNGs).

Figures are drawn on ``matplotlib.figure.Figure`` with the Agg canvas directly, so nothing
touches pyplot's global state or the user's backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

_DPI = 120
_HISTOGRAM_BINS = 40


def _figure(width_in: float = 6.0, height_in: float = 4.0) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def error_histogram(errors: NDArray[np.float64], path: Path) -> None:
    """Fig. 6(a): distribution of network output minus NMPC label over all test outputs."""
    figure = _figure()
    ax = figure.add_subplot()
    values = np.asarray(errors).ravel()
    ax.hist(values, bins=_HISTOGRAM_BINS, color="tab:blue", edgecolor="white")
    ax.axvline(0.0, color="tab:orange", linewidth=1.0, label="zero error")
    ax.set_xlabel("error e = Y*(X) - Y(X) [-]")
    ax.set_ylabel("instances")
    ax.set_title(f"Error histogram, test drives ({values.size} outputs)")
    ax.legend()
    figure.savefig(path)


def learning_curves(curves: dict[str, list[float]], best_epoch: int, path: Path) -> None:
    """Fig. 6(b): train / validation / test MSE per epoch, the kept epoch marked."""
    figure = _figure()
    ax = figure.add_subplot()
    colours = {"train": "tab:blue", "validation": "tab:green", "test": "tab:red"}
    for name, values in curves.items():
        ax.semilogy(np.arange(len(values)), values, label=name, color=colours.get(name))
    best = curves["validation"][best_epoch]
    ax.axvline(best_epoch, color="grey", linestyle=":", linewidth=1.0)
    ax.plot([best_epoch], [best], "o", color="tab:green", fillstyle="none")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean squared error [-]")
    ax.set_title(f"Best validation performance {best:.3g} at epoch {best_epoch}")
    ax.legend()
    figure.savefig(path)


def structure_search_plot(search: list[dict[str, Any]], path: Path) -> None:
    """Validation MSE of every training of every structure visited."""
    figure = _figure()
    ax = figure.add_subplot()
    labels = ["{" + ",".join(map(str, entry["hidden_layers"])) + "}" for entry in search]
    for i, entry in enumerate(search):
        values = [t["validation_mse"] for t in entry["trainings"]]
        ax.semilogy([i] * len(values), values, "o", color="tab:blue", fillstyle="none")
        ax.semilogy([i], [entry["best_validation_mse"]], "o", color="tab:blue")
    ax.set_xticks(range(len(labels)), labels)
    ax.set_xlabel("hidden layers")
    ax.set_ylabel("validation MSE [-]")
    ax.set_title("Structure search (filled: best of the trainings)")
    figure.savefig(path)
