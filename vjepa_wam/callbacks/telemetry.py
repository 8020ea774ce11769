"""Training telemetry for TensorBoard: samples/s, data-wait fraction, accelerator memory, HParams metrics."""

from __future__ import annotations

import time

import lightning as L
import torch

from vjepa_wam.core import constants as K
from vjepa_wam.core.settings import POSITIVE_INT, check_settings


def _batch_size(batch: dict) -> int:
    return int(batch[K.STATE].shape[0])


class TrainingTelemetry(L.Callback):
    """Logs ``perf/samples_per_s``, ``perf/data_wait_fraction`` and (on GPU) ``perf/cuda_mem_*_gib``; at the end of
    fit, records the final losses as TensorBoard HParams metrics (``hp/*``) so runs of a sweep compare in one table.

    Args:
        every_n_steps: logging cadence.
    """

    SETTINGS = {"every_n_steps": POSITIVE_INT}

    def __init__(self, every_n_steps: int = 10) -> None:
        check_settings("TrainingTelemetry", TrainingTelemetry, locals())
        self.every_n_steps = every_n_steps
        self._t_end: float | None = None
        self._wait = self._busy = 0.0
        self._samples = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        now = time.perf_counter()
        if self._t_end is not None:
            self._wait += now - self._t_end
        self._t_start = now

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        now = time.perf_counter()
        self._busy += now - self._t_start
        self._samples += _batch_size(batch) if isinstance(batch, dict) and K.STATE in batch else 0
        self._t_end = now
        if (trainer.global_step + 1) % self.every_n_steps:
            return
        total = self._wait + self._busy
        if total > 0:
            pl_module.log("perf/samples_per_s", self._samples * trainer.world_size / total, on_step=True)
            pl_module.log("perf/data_wait_fraction", self._wait / total, on_step=True)
        if torch.cuda.is_available() and pl_module.device.type == "cuda":
            pl_module.log("perf/cuda_mem_allocated_gib", torch.cuda.memory_allocated() / 2**30, on_step=True)
            pl_module.log("perf/cuda_mem_reserved_gib", torch.cuda.memory_reserved() / 2**30, on_step=True)
        self._wait = self._busy = 0.0
        self._samples = 0

    def on_fit_start(self, trainer, pl_module) -> None:
        if trainer.logger is not None:
            metrics = {"hp/final_loss": float("nan"), "hp/final_loss_future": float("nan")}
            trainer.logger.log_hyperparams(_flat_hparams(pl_module.hparams), metrics)

    def on_fit_end(self, trainer, pl_module) -> None:
        if trainer.logger is None:
            return
        m = trainer.callback_metrics
        final = {f"hp/final_{k.split('/')[-1]}": float(v) for k, v in m.items()
                 if k in (f"train/{K.LOSS_TOTAL}", f"train/{K.LOSS_FUTURE}", f"train/{K.LOSS_ACTION}")}
        if final:
            trainer.logger.log_metrics(final, step=trainer.global_step)


def _flat_hparams(hparams) -> dict:
    """Scalars by dotted name (dataclasses such as ``wam`` and its ``predictor`` flattened field by field)."""
    import dataclasses

    out: dict = {}
    for k, v in dict(hparams).items():
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            out |= _flat_hparams({f"{k}.{f.name}": getattr(v, f.name) for f in dataclasses.fields(v)})
        elif isinstance(v, (int, float, str, bool)) or v is None:
            out[k] = "none" if v is None else v
        else:
            out[k] = str(v)
    return out
