"""A training-time budget that holds across resumes, with the checkpoints that make resuming possible.

``TimeBudget(seconds, dirpath)`` adds up the wall time of the training batches (kept in the checkpoint, so a resumed
run continues the count), stops training once it reaches ``seconds``, and writes ``<dirpath>/last.ckpt`` every
``every_n_steps`` steps and when it stops (through a temporary file and a rename: a crash never leaves a partial
checkpoint).  ``vjepa-wam fit ... --ckpt_path <dirpath>/last.ckpt`` resumes; a run whose budget is spent stops after
one step.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import lightning as L

from vjepa_wam.core.io import atomic_path
from vjepa_wam.core.settings import POSITIVE_INT, Free, Range, check_settings


class TimeBudget(L.Callback):
    """Stops a fit after ``seconds`` of training (all resumed runs together) and checkpoints it.

    Args:
        seconds: training wall time allowed.
        dirpath: where ``last.ckpt`` goes.
        every_n_steps: checkpoint cadence in optimizer steps.
    """

    SETTINGS = {"seconds": Range(lo=0, lo_open=True), "dirpath": Free("a directory, created when missing"),
                "every_n_steps": POSITIVE_INT}

    def __init__(self, seconds: float, dirpath: str, every_n_steps: int = 100) -> None:
        check_settings("TimeBudget", TimeBudget, locals())
        self.seconds, self.dirpath, self.every_n_steps = float(seconds), Path(dirpath), every_n_steps
        self.elapsed = 0.0
        self._started: float | None = None

    @property
    def last(self) -> Path:
        return self.dirpath / "last.ckpt"

    def on_train_batch_start(self, trainer: L.Trainer, *args: Any) -> None:
        self._started = time.monotonic()

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        if self._started is not None:
            self.elapsed += time.monotonic() - self._started
        if self.elapsed >= self.seconds:
            trainer.should_stop = True
            self.save(trainer)
        elif trainer.global_step % self.every_n_steps == 0:
            self.save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.save(trainer)  # max_steps reached (or the budget spent): the final state

    def save(self, trainer: L.Trainer) -> None:
        self.dirpath.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.last) as tmp:
            trainer.save_checkpoint(tmp)

    def state_dict(self) -> dict[str, Any]:
        return {"elapsed": self.elapsed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.elapsed = float(state_dict["elapsed"])
