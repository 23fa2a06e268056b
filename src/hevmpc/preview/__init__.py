"""Imperfect preview: forecasters of the next N steps' speed from what the car has seen so far.

The simulator (``hevmpc.sim.simulate(..., preview=...)``) builds the observation's preview from a
forecast instead of the cycle's true future; the plant still drives the true cycle. Kinds:
``perfect`` (the true future, the paper's assumption), ``constant``, ``decay``, ``markov``
(``hevmpc.preview.forecasters``), ``nn`` (``hevmpc.preview.neural``); predictor folders and the
shipped predictors in ``hevmpc.preview.predictor``; ``hevmpc predict fit`` in ``hevmpc.preview.cli``.
"""

from hevmpc.preview.forecasters import (
    DEFAULT_DECAY_TIME_CONSTANT_S,
    ConstantForecaster,
    DecayForecaster,
    Forecaster,
    MarkovBins,
    MarkovChain,
    MarkovForecaster,
    fit_decay,
    fit_markov,
    forecast_drive,
    forecast_rmse_mps,
)
from hevmpc.preview.neural import NeuralForecaster, fit_neural
from hevmpc.preview.predictor import (
    PERFECT,
    PREVIEW_KINDS,
    ForecastPreview,
    fit_forecaster,
    forecast_preview,
    load_predictor,
    make_forecaster,
    pooled_rmse_mps,
    save_predictor,
    shipped_predictor,
    training_route,
)

__all__ = [
    "DEFAULT_DECAY_TIME_CONSTANT_S",
    "PERFECT",
    "PREVIEW_KINDS",
    "ConstantForecaster",
    "DecayForecaster",
    "ForecastPreview",
    "Forecaster",
    "MarkovBins",
    "MarkovChain",
    "MarkovForecaster",
    "NeuralForecaster",
    "fit_decay",
    "fit_forecaster",
    "fit_markov",
    "fit_neural",
    "forecast_drive",
    "forecast_preview",
    "forecast_rmse_mps",
    "load_predictor",
    "make_forecaster",
    "pooled_rmse_mps",
    "save_predictor",
    "shipped_predictor",
    "training_route",
]
