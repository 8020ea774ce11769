"""A trained policy as plain parts: :class:`PolicyConfig` (what ``config.json`` of an export holds) and the model
weights, read from a Lightning checkpoint without the LightningModule or from an exported folder.

The frozen encoder and the text encoder are never stored: they are rebuilt from their registry names (+ weights
paths), and the encoder's preprocessing-contract key is checked against the one the policy was trained with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch

from vjepa_wam.core.io import read_json
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.models.config import WAMConfig
from vjepa_wam.models.wam import WorldActionModel
from vjepa_wam.core.settings import POSITIVE_INT, Free, Nested, Setting, check_settings

CKPT_KEY = "vjepa_wam"  # the checkpoint entry the training stages write (``vjepa_wam.modules.base``)
FORMAT = "vjepa_wam.policy/2"
#: formats this version refuses, with what to do instead
OLDER_FORMATS = ("vjepa_wam.policy/1",)
# Control steps between the context tubelet's two frames (docs/reference.md "Token geometry": frames t-4 and t).
PAST_OFFSET = 4


@dataclass
class PolicyConfig:
    """Everything a trained world-action policy needs besides its weights: the model's settings plus what is not a
    model fact.

    Args:
        model: the model's settings (:class:`WAMConfig`: encoder, text encoder, views, widths, chunk, tubelets,
            predictor, expert, Euler steps, blind), as the checkpoint recorded them.
        encoder_contract_key: the preprocessing contract's key the policy was trained with.
        normalizer: ``{"mode", "actions_low", "actions_high", "state_low", "state_high"}`` (lists).
        past_offset: control steps between the past and the current frame of an observation.
        encoder_weights_sha256: sha256 of the encoder weights the policy was trained with (None: the seeded init):
            the rebuilt encoder's weights must match it.
        training: provenance (stage, global step, epoch), for the model card.
        embodiment: what the actions mean on the robot, for clients: ``control_hz`` (the rate the chunk's steps
            are executed at), ``action_space`` (e.g. ``"delta end-effector pose + gripper"``), ``gripper``
            (e.g. ``"-1 open, +1 closed"``); missing keys are not recorded (set by ``vjepa-wam export`` /
            ``serve`` flags, :func:`add_embodiment_arguments`).
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "model": Nested(WAMConfig),
        "encoder_contract_key": Free("compared with the rebuilt encoder's contract"),
        "normalizer": Free("statistics, checked by the normalizer"), "past_offset": POSITIVE_INT,
        "encoder_weights_sha256": Free("a hex digest, compared with the weights"),
        "training": Free("provenance for the model card, never read back"),
        "embodiment": Free("what the actions mean on the robot, for clients (control_hz > 0 checked by its flag)"),
    }

    model: WAMConfig
    encoder_contract_key: str
    normalizer: dict[str, Any]
    past_offset: int = PAST_OFFSET
    encoder_weights_sha256: str | None = None
    training: dict[str, Any] = field(default_factory=dict)
    embodiment: dict[str, Any] = field(default_factory=dict)

    # -- reading ---------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], source: str = "checkpoint") -> PolicyConfig:
        """The config of a world-action training checkpoint (``torch.load`` of a ``.ckpt``): the recorded
        ``WAMConfig`` and the encoder identity and statistics of its ``vjepa_wam`` entry."""
        meta = ckpt.get(CKPT_KEY) or {}
        if meta.get("stage") != "world_action":
            raise ValueError(f"{source}: a policy needs a world_action checkpoint, found stage {meta.get('stage')!r}")
        if "wam" not in meta:
            raise ValueError(f"{source}: the checkpoint records no model config ({CKPT_KEY}.wam): it was written by an "
                             "older vjepa_wam, before the model's settings were one object; retrain it with this one")
        if not meta.get("normalizer"):
            raise ValueError(f"{source}: the checkpoint carries no normalization statistics (train with a datamodule)")
        norm, enc = meta["normalizer"], meta["encoder"]
        return cls(
            model=WAMConfig.from_dict(meta["wam"], f"{source}: {CKPT_KEY}.wam"),
            encoder_weights_sha256=enc.get("weights_sha256"), encoder_contract_key=enc["contract_key"],
            normalizer={"mode": norm["_extra_state"]["mode"],
                        **{k: norm[k].tolist() for k in ("actions_low", "actions_high", "state_low", "state_high")}},
            training={"stage": meta["stage"], "global_step": ckpt.get("global_step"), "epoch": ckpt.get("epoch")},
        ).checked(source)  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> PolicyConfig:
        """Strict: a missing or an unknown field (of the model's settings too) is an error naming it."""
        if data.get("format") in OLDER_FORMATS:
            raise ValueError(f"{source}: format {data.get('format')!r} is an older export (the model's settings "
                             f"flat); this version reads {FORMAT!r}: re-export the checkpoint with `vjepa-wam export "
                             "--ckpt_path CKPT --out DIR`")
        if data.get("format") != FORMAT:
            raise ValueError(f"{source}: format {data.get('format')!r}, expected {FORMAT!r}")
        fields = {f.name for f in dataclasses.fields(cls)}
        body = {k: v for k, v in data.items() if k != "format"}
        unknown, missing = sorted(set(body) - fields), sorted(
            f.name for f in dataclasses.fields(cls)
            if f.name not in body and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        )  # fmt: skip
        if unknown or missing:
            raise ValueError(f"{source}: unknown fields {unknown}, missing fields {missing}")
        body["model"] = WAMConfig.from_dict(body["model"], f"{source}: model")
        return cls(**body).checked(source)

    def checked(self, source: str) -> PolicyConfig:
        """Itself, once every field is within its declared range (``vjepa_wam.core.settings``); ``source`` names it."""
        check_settings(source, PolicyConfig, vars(self))
        self.model.checked(f"{source}: model")
        return self

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, **dataclasses.asdict(self)}

    # -- building --------------------------------------------------------------------------------------
    def encoder_contract(self):
        return self.model.encoder_contract()

    def build_model(self) -> WorldActionModel:
        return self.model.build_model()

    def build_encoder(self, device: str | torch.device = "cpu"):
        """The frozen encoder, rebuilt; its contract must be the one the policy was trained with."""
        from vjepa_wam.encoders.registry import encoder_entry, weights_identity

        m = self.model
        if self.encoder_weights_sha256 is not None:
            found = weights_identity(m.encoder, m.encoder_weights)
            if found != self.encoder_weights_sha256:
                shipped = encoder_entry(m.encoder).default_weights
                where = m.encoder_weights or shipped or "its seeded init (no weights)"
                raise ValueError(
                    f"encoder {m.encoder!r}: {where} now has sha256 {found}, the policy was trained with "
                    f"{self.encoder_weights_sha256}: its latents would differ. Restore those weights (or retrain)"
                )
        encoder = m.build_encoder(device=device)
        if encoder.contract.key() != self.encoder_contract_key:
            raise ValueError(
                f"encoder {m.encoder!r} now has preprocessing contract {encoder.contract.key()}, the policy was "
                f"trained with {self.encoder_contract_key}: its latents would differ"
            )
        return encoder

    def build_text_encoder(self, device: str | torch.device = "cpu"):
        from vjepa_wam.text import build_text_encoder

        return build_text_encoder(self.model.text_encoder, self.model.text_encoder_path, device=device)

    def build_normalizer(self) -> Normalizer:
        n = self.normalizer
        low, high = {"quantile": ("q01", "q99"), "minmax": ("min", "max")}[n["mode"]]
        stats = {part: {low: n[f"{part}_low"], high: n[f"{part}_high"]} for part in ("actions", "state")}
        return Normalizer(stats, n["mode"])


EMBODIMENT_FIELDS = {"control_hz": float, "action_space": str, "gripper": str}


def add_embodiment_arguments(ap) -> None:
    """``--control-hz``, ``--action-space``, ``--gripper``: :attr:`PolicyConfig.embodiment` (export and serve)."""
    ap.add_argument("--control-hz", type=float, default=None, help="the rate the chunk's actions are executed at")
    ap.add_argument("--action-space", default=None, help="what an action is, e.g. 'delta EEF pose (6) + gripper (1)'")
    ap.add_argument("--gripper", default=None, help="the gripper dimension's convention, e.g. '-1 open, +1 closed'")


def with_embodiment(config: PolicyConfig, args) -> PolicyConfig:
    """``config`` with the embodiment flags that were given (the others kept)."""
    given = {k: getattr(args, k) for k in EMBODIMENT_FIELDS if getattr(args, k, None) is not None}
    if given.get("control_hz") is not None and not given["control_hz"] > 0:
        raise ValueError(f"--control-hz must be > 0, got {given['control_hz']}")
    return dataclasses.replace(config, embodiment={**config.embodiment, **given}) if given else config


def read_checkpoint(path: str | Path) -> tuple[PolicyConfig, dict[str, torch.Tensor]]:
    """(config, model state dict) of a world-action Lightning checkpoint, without the LightningModule."""
    from vjepa_wam.core.checkpoint_file import read_checkpoint

    ckpt = read_checkpoint(path, "--ckpt_path")
    config = PolicyConfig.from_checkpoint(ckpt, str(path))
    state = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    return config, state


def read_config(path: str | Path) -> PolicyConfig:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy config not found: {path}")
    return PolicyConfig.from_dict(read_json(path), str(path))


#: model settings that are paths on the training machine: the served weights are compared by content instead
PATH_FIELDS = ("encoder_weights", "text_encoder_path")


def check_run_config(config: PolicyConfig, run: dict[str, Any], source: str) -> PolicyConfig:
    """``config`` checked against a run's merged YAML (``--config`` files): every model setting the YAML names
    (``model.init_args.wam``) must be the checkpoint's (one clear error naming the field otherwise); the data's
    ``clip_offsets`` give the past frame's offset.  Returns the config with that offset."""
    named = ((run.get("model") or {}).get("init_args") or {}).get("wam") or {}
    ours = config.model.to_dict()
    differ = []
    for key, value in named.items():
        if key in PATH_FIELDS:
            continue
        mine = ours.get(key)
        if isinstance(value, dict) and isinstance(mine, dict):  # predictor / expert: the fields the YAML names
            differ += [f"model.init_args.wam.{key}.{k}: config {v!r}, checkpoint {mine.get(k)!r}"
                       for k, v in value.items() if mine.get(k) != v]
        elif key in ours and mine != value:
            differ.append(f"model.init_args.wam.{key}: config {value!r}, checkpoint {mine!r}")
    if differ:
        raise ValueError(f"{source} does not describe this checkpoint: " + "; ".join(differ))
    offsets = ((run.get("data") or {}).get("init_args") or {}).get("clip_offsets")
    if offsets:
        if offsets[0] >= 0 or 0 not in offsets:
            raise ValueError(f"{source}: data.init_args.clip_offsets {offsets} has no past frame before 0")
        return dataclasses.replace(config, past_offset=-int(offsets[0]))
    return config
