"""Batch keys and the shape-letter legend, defined once and read everywhere.

Shape letters used in tensor names across the package (``video_BVTCHW``, ``latents_BND``, ...):

    B  batch                      V  camera views              T  clip frames
    C  pixel channels (3, RGB)    H, W  pixel height / width   D  latent (feature) width
    N  latent tokens, ordered (tubelet, view, row, column)     L  text tokens
    E  text feature width         S  proprioceptive state dims
    K  action-chunk steps (the chunk length, "H" in the paper) A  action dims
    h  attention heads            d  head dim                  M  model (hidden) width

Conventions
    * ``video`` is uint8 RGB in [0, 255], shape (B, V, T, C, H, W), frames at the clip offsets of the
      dataset (docs/reference.md "Token geometry"); the frozen encoder entry owns resizing and normalization.
    * ``context_latents`` are the raw encoder outputs of the context tubelets; ``target_latents`` are
      layer-normed (no affine) encoder outputs at the future tubelets.  Both (B, N, D), token order
      (tubelet, view, row, column).
    * ``text_mask`` and ``action_mask`` are boolean, True where the entry is valid.
    * ``state`` and ``actions`` are normalized with the dataset statistics (``data/normalization.py``).
"""

from __future__ import annotations

# -- batch keys ---------------------------------------------------------------------------------------
SAMPLE_ID = "sample_id"  # str, "<episode key>/<decision step>", identical in cached and online modes
INSTRUCTION = "instruction"  # str, the raw task instruction
VIDEO = "video"  # uint8 (B, V, T, C, H, W): online-latent mode only
CONTEXT_LATENTS = "context_latents"  # float (B, N_ctx, D)
TARGET_LATENTS = "target_latents"  # float (B, N_fut, D), layer-normed over D
TEXT_TOKENS = "text_tokens"  # float (B, L, E)
TEXT_MASK = "text_mask"  # bool (B, L)
STATE = "state"  # float (B, S), normalized
ACTIONS = "actions"  # float (B, K, A), normalized
ACTION_MASK = "action_mask"  # bool (B, K, A): False at padded chunk steps (episode end) / unused dims

BATCH_KEYS_LATENT = (CONTEXT_LATENTS, TARGET_LATENTS, TEXT_TOKENS, TEXT_MASK, STATE)
BATCH_KEYS_ACTION = (ACTIONS, ACTION_MASK)

# -- loss / metric names (logged as "<split>/<name>") --------------------------------------------------
LOSS_ACTION = "loss_action"
LOSS_FUTURE = "loss_future"
LOSS_TOTAL = "loss"

# -- environment ---------------------------------------------------------------------------------------
ENV_DATA_ROOT = "VJEPA_WAM_DATA"  # default root of datasets and shards in shipped configs
ENV_RUNS_ROOT = "VJEPA_WAM_RUNS"  # default root of TensorBoard runs

# -- seeds ---------------------------------------------------------------------------------------------
DEFAULT_SEED = 7  # the paper's seed; used only when neither the config nor ``seed_everything`` sets one
SEED_ENV = "PL_GLOBAL_SEED"  # where Lightning's seed_everything (and LightningCLI's ``seed_everything:``) leaves it


def run_seed(seed: int | None) -> int:
    """``seed`` when set on purpose, else the run's ``seed_everything`` value, else :data:`DEFAULT_SEED`."""
    import os

    if seed is not None:
        return int(seed)
    return int(os.environ.get(SEED_ENV, DEFAULT_SEED))
