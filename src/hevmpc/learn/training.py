"""Training one network: Levenberg-Marquardt (the paper's) or Adam, with early stopping.

The network is a function of one flat parameter vector (layer by layer, W (out x in) row-major
then b), so both optimisers and the Jacobian work on the same thing. Data arrive normalised
(``hevmpc.policies.network``); the loss is the mean squared error on normalised outputs, and every
reported error is in units of u.

Levenberg-Marquardt (Hagan & Menhaj 1994, the paper's ref. 19; MATLAB ``trainlm``): per epoch
the Jacobian J of all residuals e, then steps dx = (J'J + mu I)^-1 J'e with mu raised by
``mu_increase`` until the training error falls, and lowered by ``mu_decrease`` after it does.
J is built analytically by backpropagation in blocks of ``chunk_rows`` samples, so memory stays
at one block plus the P x P normal matrix.

Early stopping (both optimisers): the parameters with the lowest validation error are kept;
training stops after ``patience`` epochs without a new best.

A problem's ``loss`` is ``"squared"`` (the above) or ``"logistic"``: the targets are 0 / 1, the
outputs logits, the loss the binary cross-entropy of sigmoid(output), each output weighted by
``output_weight`` (full operation's mode network, a classification of the engine state). LM then
takes Gauss-Newton steps of that loss, (J'WJ + mu I) dx = J'(p - y) with W = p (1 - p) (iteratively
reweighted least squares, damped as above); Adam its gradient. Its curves are the mean weighted
cross-entropy (nats), not an MSE.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from hevmpc.learn.config import AdamSettings, LmSettings

FloatArray = NDArray[np.float64]
DTYPE = torch.float64
LOSSES = ("squared", "logistic")
"""What a network is trained on: the MSE of its outputs, or the cross-entropy of their sigmoids."""


@dataclass(frozen=True)
class Layout:
    """Sizes of the layers, input first, and where each W and b sits in the flat vector."""

    sizes: tuple[int, ...]

    @property
    def n_params(self) -> int:
        """Number of parameters: every layer's weights and biases."""
        return sum(a * b + b for a, b in zip(self.sizes[:-1], self.sizes[1:], strict=True))

    def slices(self) -> list[tuple[slice, slice, tuple[int, int]]]:
        """Per layer: the slices of its W and b in the flat vector and W's shape (out, in)."""
        out, start = [], 0
        for a, b in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            w = slice(start, start + a * b)
            bias = slice(w.stop, w.stop + b)
            out.append((w, bias, (b, a)))
            start = bias.stop
        return out

    def unflatten(self, theta: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, (W, b) as views of ``theta``, W shaped (out, in)."""
        return [(theta[w].view(shape), theta[b]) for w, b, shape in self.slices()]

    def to_numpy(self, theta: torch.Tensor) -> tuple[list[FloatArray], list[FloatArray]]:
        """Copies of each layer's W and of each layer's b as NumPy arrays, detached from autograd."""
        layers = self.unflatten(theta.detach())
        return [w.numpy().copy() for w, _ in layers], [b.numpy().copy() for _, b in layers]


def init_params(layout: Layout, generator: torch.Generator) -> torch.Tensor:
    """Glorot-uniform weights and zero biases, drawn from ``generator`` only."""
    theta = torch.zeros(layout.n_params, dtype=DTYPE)
    for w, _, (n_out, n_in) in layout.slices():
        limit = math.sqrt(6.0 / (n_in + n_out))
        theta[w] = (torch.rand(n_out * n_in, generator=generator, dtype=DTYPE) * 2.0 - 1.0) * limit
    return theta


def forward(layout: Layout, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """tanh hidden layers, linear output."""
    layers = layout.unflatten(theta)
    h = x
    for w, b in layers[:-1]:
        h = torch.tanh(torch.addmm(b, h, w.T))
    w, b = layers[-1]
    return torch.addmm(b, h, w.T)


def jacobian(layout: Layout, theta: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Outputs (B, n_out) and their Jacobian (B * n_out, P) with respect to theta, by
    backpropagation of each output through the layers (rows sample-major, like ``out.reshape(-1)``)."""
    layers = layout.unflatten(theta)
    activations = [x]
    h = x
    for w, b in layers[:-1]:
        h = torch.tanh(torch.addmm(b, h, w.T))
        activations.append(h)
    w_last, b_last = layers[-1]
    out = torch.addmm(b_last, h, w_last.T)
    n, n_out = out.shape
    jac = torch.empty(n, n_out, layout.n_params, dtype=theta.dtype)
    # delta[s, o, j]: d out[s, o] / d z[s, j] of the current layer's pre-activation z
    delta = torch.eye(n_out, dtype=theta.dtype).expand(n, n_out, n_out)
    for index in range(len(layers) - 1, -1, -1):
        w_slice, b_slice, (rows, cols) = layout.slices()[index]
        a_prev = activations[index]
        jac[:, :, w_slice] = (delta[:, :, :, None] * a_prev[:, None, None, :]).reshape(n, n_out, rows * cols)
        jac[:, :, b_slice] = delta
        if index:
            w = layers[index][0]
            delta = (delta @ w) * (1.0 - a_prev * a_prev)[:, None, :]
    return out, jac.reshape(n * n_out, layout.n_params)


@dataclass(eq=False)
class TrainingRun:
    """One training of one structure: the best parameters by validation and the curves."""

    layout: Layout
    theta: torch.Tensor
    optimizer: str
    epochs: int
    best_epoch: int
    stop_reason: str
    seconds: float
    curves: dict[str, list[float]] = field(default_factory=dict)
    """``train``, ``validation`` (and ``test`` if given): MSE in u units (a logistic problem's:
    its mean weighted cross-entropy), epoch 0 = initial."""
    elapsed_s: list[float] = field(default_factory=list)
    """Wall-clock time from the start of the training at each point of the curves."""

    @property
    def validation_mse(self) -> float:
        """Validation MSE in u units at the best epoch: that of the parameters kept."""
        return self.curves["validation"][self.best_epoch]

    @property
    def train_mse(self) -> float:
        """Training MSE in u units at the best epoch."""
        return self.curves["train"][self.best_epoch]


@dataclass(frozen=True)
class Problem:
    """Normalised data of one split; ``output_scale`` turns normalised residuals into u.

    ``loss`` ``"logistic"``: the targets are 0 / 1 and each output's cross-entropy weighs its
    ``output_weight`` (``output_scale`` unused)."""

    x_train: torch.Tensor
    y_train: torch.Tensor
    x_val: torch.Tensor
    y_val: torch.Tensor
    output_scale: torch.Tensor
    x_test: torch.Tensor | None = None
    y_test: torch.Tensor | None = None
    loss: str = "squared"
    output_weight: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}: one of {', '.join(LOSSES)}")

    @property
    def logistic(self) -> bool:
        """Whether the outputs are logits trained on the cross-entropy."""
        return self.loss == "logistic"

    def weight(self) -> torch.Tensor:
        """Each output's weight in the logistic loss (1 where none is given)."""
        if self.output_weight is None:
            return torch.ones(self.y_train.shape[1], dtype=DTYPE)
        return self.output_weight

    def loss_sum(self, out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The training loss summed over samples and outputs (what LM's steps must lower)."""
        if self.logistic:
            ce = torch.nn.functional.binary_cross_entropy_with_logits(out, y, reduction="none")
            return torch.sum(ce * self.weight())
        return torch.sum((out - y) ** 2)

    def loss_mean(self, out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The training loss per sample and output (Adam's)."""
        if self.logistic:
            return self.loss_sum(out, y) / y.numel()
        return torch.mean((out - y) ** 2)

    @classmethod
    def from_numpy(
        cls,
        train: tuple[FloatArray, FloatArray],
        validation: tuple[FloatArray, FloatArray],
        output_scale: FloatArray,
        test: tuple[FloatArray, FloatArray] | None = None,
        loss: str = "squared",
        output_weight: FloatArray | None = None,
    ) -> Problem:
        """The split's arrays as float64 tensors (``test`` and ``output_weight`` optional)."""

        def t(a: FloatArray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=DTYPE)

        return cls(
            t(train[0]),
            t(train[1]),
            t(validation[0]),
            t(validation[1]),
            t(output_scale),
            t(test[0]) if test else None,
            t(test[1]) if test else None,
            loss,
            None if output_weight is None else t(output_weight),
        )


class _Monitor:
    """Records the curves each epoch and keeps the best parameters by validation error."""

    def __init__(self, layout: Layout, problem: Problem, patience: int) -> None:
        self.layout, self.problem, self.patience = layout, problem, patience
        self.curves: dict[str, list[float]] = {"train": [], "validation": []}
        if problem.x_test is not None:
            self.curves["test"] = []
        self.best = math.inf
        self.best_epoch = 0
        self.best_theta: torch.Tensor | None = None
        self.fails = 0
        self.start = time.perf_counter()
        self.elapsed_s: list[float] = []

    def _mse(self, theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> float:
        out = forward(self.layout, theta, x)
        if self.problem.logistic:  # the mean weighted cross-entropy per sample and output
            return float(self.problem.loss_mean(out, y))
        residual = (out - y) * self.problem.output_scale
        return float(torch.mean(residual * residual))

    def record(self, theta: torch.Tensor) -> bool:
        """Log this epoch; True when training should stop for lack of validation progress."""
        p = self.problem
        self.elapsed_s.append(time.perf_counter() - self.start)
        with torch.no_grad():
            self.curves["train"].append(self._mse(theta, p.x_train, p.y_train))
            val = self._mse(theta, p.x_val, p.y_val)
            self.curves["validation"].append(val)
            if p.x_test is not None and p.y_test is not None:
                self.curves["test"].append(self._mse(theta, p.x_test, p.y_test))
        epoch = len(self.curves["validation"]) - 1
        if val < self.best:
            self.best, self.best_epoch, self.best_theta, self.fails = val, epoch, theta.detach().clone(), 0
        else:
            self.fails += 1
        return self.fails >= self.patience


EpochCallback = Callable[[], None]


def train_lm(
    layout: Layout,
    problem: Problem,
    settings: LmSettings,
    max_epochs: int,
    generator: torch.Generator,
    on_epoch: EpochCallback | None = None,
) -> TrainingRun:
    """Levenberg-Marquardt with Marquardt's damping adaptation and early stopping."""
    start = time.perf_counter()
    theta = init_params(layout, generator)
    x, y = problem.x_train, problem.y_train
    monitor = _Monitor(layout, problem, settings.patience)
    monitor.record(theta)
    eye = torch.eye(layout.n_params, dtype=DTYPE)
    mu = settings.mu_initial
    stop = "max_epochs"
    epoch = 0
    weight = problem.weight()
    with torch.no_grad():
        sse = float(problem.loss_sum(forward(layout, theta, x), y))
        for epoch in range(1, max_epochs + 1):  # noqa: B007 - epoch is reported after the loop
            jtj = torch.zeros(layout.n_params, layout.n_params, dtype=DTYPE)
            jte = torch.zeros(layout.n_params, dtype=DTYPE)
            for s in range(0, x.shape[0], settings.chunk_rows):
                out, jac = jacobian(layout, theta, x[s : s + settings.chunk_rows])
                target = y[s : s + settings.chunk_rows]
                if problem.logistic:  # Gauss-Newton of the cross-entropy: J'WJ, J'(p - y)
                    p = torch.sigmoid(out)
                    residual = (weight * (p - target)).reshape(-1)
                    curvature = (weight * p * (1.0 - p)).reshape(-1)
                    jtj.addmm_(jac.T, jac * curvature[:, None])
                else:  # squared: J'J, J'e
                    residual = (out - target).reshape(-1)
                    jtj.addmm_(jac.T, jac)
                jte.addmv_(jac.T, residual)
            if float(torch.linalg.vector_norm(jte)) * 2.0 / x.shape[0] < settings.min_gradient:
                stop = "min_gradient"
                break
            while mu <= settings.mu_max:
                factor, info = torch.linalg.cholesky_ex(jtj + mu * eye)
                if int(info) == 0:
                    step = torch.cholesky_solve(jte[:, None], factor)[:, 0]
                    candidate = theta - step
                    sse_new = float(problem.loss_sum(forward(layout, candidate, x), y))
                    if sse_new < sse:
                        theta, sse = candidate, sse_new
                        mu *= settings.mu_decrease
                        break
                mu *= settings.mu_increase
            if on_epoch:
                on_epoch()
            if mu > settings.mu_max:
                stop = "mu_max"
                break
            if monitor.record(theta):
                stop = "validation"
                break
    assert monitor.best_theta is not None
    return TrainingRun(
        layout,
        monitor.best_theta,
        "lm",
        epoch,
        monitor.best_epoch,
        stop,
        time.perf_counter() - start,
        monitor.curves,
        monitor.elapsed_s,
    )


def train_adam(
    layout: Layout,
    problem: Problem,
    settings: AdamSettings,
    max_epochs: int,
    generator: torch.Generator,
    on_epoch: EpochCallback | None = None,
) -> TrainingRun:
    """Adam on shuffled mini-batches (order drawn from ``generator``) with early stopping."""
    start = time.perf_counter()
    theta = init_params(layout, generator).requires_grad_(True)
    optimiser = torch.optim.Adam([theta], lr=settings.learning_rate)
    x, y = problem.x_train, problem.y_train
    monitor = _Monitor(layout, problem, settings.patience)
    monitor.record(theta)
    stop = "max_epochs"
    epoch = 0
    for epoch in range(1, max_epochs + 1):  # noqa: B007 - epoch is reported after the loop
        order = torch.randperm(x.shape[0], generator=generator)
        for s in range(0, x.shape[0], settings.batch_size):
            batch = order[s : s + settings.batch_size]
            optimiser.zero_grad(set_to_none=True)
            loss = problem.loss_mean(forward(layout, theta, x[batch]), y[batch])
            loss.backward()
            optimiser.step()
        if on_epoch:
            on_epoch()
        if monitor.record(theta):
            stop = "validation"
            break
    assert monitor.best_theta is not None
    return TrainingRun(
        layout,
        monitor.best_theta,
        "adam",
        epoch,
        monitor.best_epoch,
        stop,
        time.perf_counter() - start,
        monitor.curves,
        monitor.elapsed_s,
    )


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` intra-op threads, then restore the previous setting."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def train_one(
    optimizer: str,
    sizes: Sequence[int],
    problem: Problem,
    lm: LmSettings,
    adam: AdamSettings,
    max_epochs: int,
    seed: int,
    on_epoch: EpochCallback | None = None,
) -> TrainingRun:
    """One training from weights drawn with ``seed`` (a private torch.Generator)."""
    generator = torch.Generator().manual_seed(seed)
    layout = Layout(tuple(int(s) for s in sizes))
    if optimizer == "lm":
        return train_lm(layout, problem, lm, max_epochs, generator, on_epoch)
    if optimizer == "adam":
        return train_adam(layout, problem, adam, max_epochs, generator, on_epoch)
    raise ValueError(f"unknown optimizer {optimizer!r}")
