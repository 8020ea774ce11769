"""Filters on the executed actions: temporal ensembling of overlapping chunks and the One-Euro filter.

Both run where the actions are executed (the simulator worker's episode loop, or the robot-side loop), one
instance per episode, on raw (denormalized) actions.  Plain numpy.  Shape letters: K chunk steps, A action dims.
"""

from __future__ import annotations

import math

import numpy as np


class TemporalEnsemble:
    """Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023).

    Every chunk is stored with the control step its row 0 is for (the step of the observation it was computed
    from).  The action for step t is the weighted mean of every stored chunk's prediction for t, weights
    ``exp(-decay * i)`` with ``i = 0`` the oldest (ACT's convention, ``decay > 0``: older plans count more, which
    damps a plan that flips between two targets; ``decay < 0``: newer plans count more, which shortens the lag of
    the blend behind the newest plan).  Chunks that no longer cover t are dropped.

    Args:
        decay: the weight decay per newer chunk (0: a plain mean; negative: newer chunks weigh more).
    """

    def __init__(self, decay: float = 0.1) -> None:
        if not math.isfinite(decay):
            raise ValueError(f"TemporalEnsemble: decay must be a finite number, got {decay}")
        self.decay = float(decay)
        self._chunks: list[tuple[int, np.ndarray]] = []  # (step of row 0, (K, A)), oldest first

    def add(self, start_step: int, chunk_KA: np.ndarray) -> None:
        self._chunks.append((int(start_step), np.asarray(chunk_KA, dtype=np.float64)))

    def action(self, step: int) -> np.ndarray:
        """(A,) blend of the stored predictions for ``step``; ValueError when no chunk covers it."""
        self._chunks = [(s, c) for s, c in self._chunks if step < s + len(c)]
        predictions = [c[step - s] for s, c in self._chunks if s <= step]
        if not predictions:
            raise ValueError(f"TemporalEnsemble: no stored chunk predicts step {step}")
        weights = np.exp(-self.decay * np.arange(len(predictions)))
        return weights @ np.stack(predictions) / weights.sum()


class OneEuroFilter:
    """The One-Euro filter (Casiez, Roussel and Vogel, CHI 2012) at a fixed rate, per dim of a vector signal.

    A first-order low-pass whose cutoff rises with the signal's speed: ``cutoff = min_cutoff + beta * |dx|``,
    where ``dx`` is the low-passed (at ``d_cutoff``) finite difference; smoothing factor
    ``alpha = 1 / (1 + rate / (2 pi cutoff))``.  The first sample passes unchanged; a constant signal stays
    exactly constant.

    Args:
        rate_hz: samples per second (the control rate).
        min_cutoff: cutoff (Hz) at rest.
        beta: speed coefficient.
        d_cutoff: cutoff (Hz) of the speed estimate.
    """

    def __init__(self, rate_hz: float, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0) -> None:
        if rate_hz <= 0 or min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError(f"OneEuroFilter needs rate_hz, min_cutoff, d_cutoff > 0 and beta >= 0 (got {rate_hz}, "
                             f"{min_cutoff}, {d_cutoff}, {beta})")
        self.rate, self.min_cutoff, self.beta, self.d_cutoff = float(rate_hz), min_cutoff, beta, d_cutoff
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None

    def alpha(self, cutoff: np.ndarray | float) -> np.ndarray:
        return 1.0 / (1.0 + self.rate / (2.0 * math.pi * np.asarray(cutoff, dtype=np.float64)))

    def reset(self) -> None:
        self._x = self._dx = None

    def __call__(self, x_A: np.ndarray) -> np.ndarray:
        x_A = np.asarray(x_A, dtype=np.float64)
        if self._x is None or self._dx is None:
            self._x, self._dx = x_A.copy(), np.zeros_like(x_A)
            return x_A.copy()
        dx = (x_A - self._x) * self.rate
        self._dx = self._dx + self.alpha(self.d_cutoff) * (dx - self._dx)
        cutoff = self.min_cutoff + self.beta * np.abs(self._dx)
        self._x = self._x + self.alpha(cutoff) * (x_A - self._x)  # x - x_hat == 0 keeps a constant exact
        return self._x.copy()
