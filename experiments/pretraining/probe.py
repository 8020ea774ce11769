"""Linear probes of a frozen encoder on the demo task: which cell each cube is in, and where the gripper is.

The probe split of the pretraining corpus (``experiments.video_corpus``: unshifted demo-task episodes of their own
seeds) gives (past, current) frame pairs 4 env steps apart, the policy's context tubelet.  Features: the encoder's
context call on the pair (``encode_context``), every token flattened (a probe must see where things are), then
standardized with the training split's statistics.  Closed-form ridge regression with the penalty chosen by
``folds``-fold cross-validation on the training episodes: one-hot targets for each cube's cell (4 classes, argmax:
a ridge classifier), the gripper's (x, y, z) in centimetres.  Episodes, not frames, are split (``train_fraction``
of them, in seed order), so no scene of the test split was seen by the probe.

Reported: ``cell_accuracy`` (mean over the two cubes; chance 0.25), ``gripper_rmse_cm``, ``gripper_r2`` on the test
split.  Shape letters: N samples, F features.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from experiments.pretraining.corpus import CorpusEpisode
from vjepa_wam.encoders.base import FrozenEncoder

ALPHAS = tuple(10.0**k for k in range(-1, 6))
CUBES = ("red", "green")


@torch.no_grad()
def probe_features(
    encoder: FrozenEncoder, episodes: Sequence[CorpusEpisode], batch: int = 64
) -> tuple[np.ndarray, dict]:
    """Flattened context latents (N, F) of every (past, current) pair, and labels: cells per cube, gripper (N, 3) cm."""
    pairs, cells, gripper, episode = [], {c: [] for c in CUBES}, [], []
    for index, item in enumerate(episodes):
        frames = torch.from_numpy(item.frames_FHWC).permute(0, 3, 1, 2)  # (F, C, H, W)
        for k in range(1, len(frames)):
            pairs.append(frames[k - 1 : k + 1])
            gripper.append(np.asarray(item.meta["eef"][k]) * 100.0)
            for cube in CUBES:
                cells[cube].append(item.meta["cells"][cube])
            episode.append(index)
    features = []
    for start in range(0, len(pairs), batch):
        video = torch.stack(pairs[start : start + batch])[:, None]  # (B, V=1, 2, C, H, W)
        features.append(encoder.encode_context(video, 1).flatten(1).float().numpy())
    labels = {
        "cells": {c: np.asarray(v) for c, v in cells.items()},
        "gripper_cm": np.stack(gripper),
        "episode": np.asarray(episode),
    }
    return np.concatenate(features), labels


def _ridge(x_NF: np.ndarray, y_NK: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge weights (F + 1, K) with an unpenalized intercept; the dual form when N < F."""
    mean_x, mean_y = x_NF.mean(0), y_NK.mean(0)
    x, y = x_NF - mean_x, y_NK - mean_y
    if len(x) < x.shape[1]:
        weights = x.T @ np.linalg.solve(x @ x.T + alpha * np.eye(len(x)), y)
    else:
        weights = np.linalg.solve(x.T @ x + alpha * np.eye(x.shape[1]), x.T @ y)
    return np.vstack([weights, mean_y - mean_x @ weights])


def _predict(weights: np.ndarray, x_NF: np.ndarray) -> np.ndarray:
    return x_NF @ weights[:-1] + weights[-1]


def fit_ridge(x_NF: np.ndarray, y_NK: np.ndarray, groups_N: np.ndarray, score: Any, folds: int = 5) -> np.ndarray:
    """Ridge weights with the penalty of :data:`ALPHAS` that cross-validates best (``score``: higher is better),
    folds by group (episode)."""
    fold_of = {g: i % folds for i, g in enumerate(np.unique(groups_N))}
    fold = np.asarray([fold_of[g] for g in groups_N])
    best, best_score = ALPHAS[0], -np.inf
    for alpha in ALPHAS:
        scores = [
            score(_predict(_ridge(x_NF[fold != f], y_NK[fold != f], alpha), x_NF[fold == f]), y_NK[fold == f])
            for f in range(folds)
        ]
        if np.mean(scores) > best_score:
            best, best_score = alpha, float(np.mean(scores))
    return _ridge(x_NF, y_NK, best)


def _accuracy(predicted: np.ndarray, onehot: np.ndarray) -> float:
    return float((predicted.argmax(1) == onehot.argmax(1)).mean())


def _neg_rmse(predicted: np.ndarray, target: np.ndarray) -> float:
    return -float(np.sqrt(((predicted - target) ** 2).sum(1).mean()))


def linear_probe(
    encoder: FrozenEncoder, episodes: Sequence[CorpusEpisode], train_fraction: float = 0.7, folds: int = 5
) -> dict[str, float]:
    """Test-split probe metrics of ``encoder`` on the probe episodes (see the module docstring)."""
    if len(episodes) < 2 * folds:
        raise ValueError(f"{len(episodes)} probe episodes: need at least {2 * folds} for {folds}-fold selection")
    x, labels = probe_features(encoder, episodes)
    train = labels["episode"] < round(train_fraction * len(episodes))
    mean, std = x[train].mean(0), x[train].std(0) + 1e-6
    x = (x - mean) / std
    groups = labels["episode"][train]
    result: dict[str, float] = {}
    for cube in CUBES:
        onehot = np.eye(4)[labels["cells"][cube]]
        weights = fit_ridge(x[train], onehot[train], groups, _accuracy, folds)
        result[f"cell_accuracy_{cube}"] = _accuracy(_predict(weights, x[~train]), onehot[~train])
    result["cell_accuracy"] = float(np.mean([result[f"cell_accuracy_{c}"] for c in CUBES]))
    target = labels["gripper_cm"]
    weights = fit_ridge(x[train], target[train], groups, _neg_rmse, folds)
    predicted = _predict(weights, x[~train])
    result["gripper_rmse_cm"] = -_neg_rmse(predicted, target[~train])
    residual = ((predicted - target[~train]) ** 2).sum()
    result["gripper_r2"] = float(1 - residual / ((target[~train] - target[~train].mean(0)) ** 2).sum())
    result["train_samples"], result["test_samples"] = int(train.sum()), int((~train).sum())
    return result
