"""The checkpoint reader's allow-list: filled by the modules that define checkpointed config classes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_the_config_modules_register_their_classes():
    from vjepa_wam.core.checkpoint_file import allowed_globals
    from vjepa_wam.control.config import ControlConfig, OneEuroConfig
    from vjepa_wam.models import ActionExpertConfig, PredictorConfig
    from vjepa_wam.models.config import WAMConfig

    allowed = allowed_globals()
    assert {WAMConfig, PredictorConfig, ActionExpertConfig, ControlConfig, OneEuroConfig} <= set(allowed)
    assert len(allowed) == len(set(allowed))


@pytest.mark.integration
def test_a_first_read_in_a_fresh_process_finds_the_classes_allowed(tmp_path):
    """A process whose first act is a checkpoint read (``serve``, ``latents --ckpt``) loads config objects; importing
    the reader alone imports neither config module."""
    import torch

    from vjepa_wam.control.config import ControlConfig
    from vjepa_wam.models.config import WAMConfig

    ckpt = tmp_path / "last.ckpt"
    wam = WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=5)
    torch.save({"state_dict": {}, "hyper_parameters": {"wam": wam, "control": ControlConfig()},
                "vjepa_wam": {"stage": "world_action", "wam": wam.to_dict()}}, ckpt)  # fmt: skip
    script = (
        "import sys\n"
        "from vjepa_wam.core.checkpoint_file import read_checkpoint\n"
        "assert 'vjepa_wam.models.config' not in sys.modules and 'vjepa_wam.control.config' not in sys.modules\n"
        f"ckpt = read_checkpoint({str(ckpt)!r})\n"
        "print(type(ckpt['hyper_parameters']['wam']).__name__, ckpt['hyper_parameters']['wam'].chunk,"
        " type(ckpt['hyper_parameters']['control']).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["WAMConfig", "5", "ControlConfig"]
