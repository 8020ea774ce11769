"""A test callback that records the sample ids every rank trains on (JSON lines, one file per rank)."""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L

from vjepa_wam.core import constants as K


class SampleIdLog(L.Callback):
    def __init__(self, directory: str) -> None:
        self.directory = Path(directory)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        with open(self.directory / f"rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps({"step": trainer.global_step, "ids": list(batch[K.SAMPLE_ID])}) + "\n")
