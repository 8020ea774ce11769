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

from vjepa_wam.io import read_json
from vjepa_wam.data.normalization import Normalizer
from vjepa_wam.models import ActionExpertConfig, PredictorConfig, TokenGeometry, WorldActionModel
from vjepa_wam.settings import FLAG, POSITIVE_INT, Free, Nested, Range, Setting, check_settings

CKPT_KEY = "vjepa_wam"  # the checkpoint entry the training stages write (``vjepa_wam.modules.base``)
FORMAT = "vjepa_wam.policy/1"
# Control steps between the context tubelet's two frames (docs/reference.md "Token geometry": frames t-4 and t).
PAST_OFFSET = 4


def _plain(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg or {})


@dataclass
class PolicyConfig:
    """Everything a trained world-action policy needs besides its weights.

    Args:
        encoder: frozen visual encoder registry name.
        encoder_weights: its weights path (None: the registry's seeded init, the tiny variants).
        image_size: encoder input side override (None: the entry's).
        encoder_contract_key: the preprocessing contract's key the policy was trained with.
        text_encoder: frozen text encoder registry name.
        text_encoder_path: its weights path (None: the entry's default).
        views: camera names in model order.
        state_dim: proprioceptive state dims.
        action_dim: action dims.
        chunk: action chunk length.
        context_tubelets: observed tubelets per view (1: frames t - past_offset and t).
        future_tubelets: predicted tubelets per view.
        predictor: ``PredictorConfig`` fields.
        expert: ``ActionExpertConfig`` fields.
        euler_steps: Euler steps of the action sampler.
        blind: every visual latent zeroed (the blind control).
        normalizer: ``{"mode", "actions_low", "actions_high", "state_low", "state_high"}`` (lists).
        past_offset: control steps between the past and the current frame of an observation.
        encoder_weights_sha256: sha256 of the encoder weights the policy was trained with (None: the seeded init,
            or an export older than this field): the rebuilt encoder's weights must match it.
        training: provenance (stage, global step, epoch), for the model card.
        embodiment: what the actions mean on the robot, for clients: ``control_hz`` (the rate the chunk's steps
            are executed at), ``action_space`` (e.g. ``"delta end-effector pose + gripper"``), ``gripper``
            (e.g. ``"-1 open, +1 closed"``); missing keys are not recorded (set by ``vjepa-wam export`` /
            ``serve`` flags, :func:`add_embodiment_arguments`).
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "encoder": Free("a registry name: the encoder registry refuses an unknown one"),
        "encoder_weights": Free("a path, compared by content with encoder_weights_sha256"),
        "image_size": Range(lo=1, integer=True, optional=True),
        "encoder_contract_key": Free("compared with the rebuilt encoder's contract"),
        "text_encoder": Free("a registry name"), "text_encoder_path": Free("a path or hub id"),
        "views": Free("camera names, checked against each observation"),
        "state_dim": POSITIVE_INT, "action_dim": POSITIVE_INT, "chunk": POSITIVE_INT,
        "context_tubelets": POSITIVE_INT, "future_tubelets": POSITIVE_INT,
        "predictor": Nested(PredictorConfig), "expert": Nested(ActionExpertConfig),
        "euler_steps": Range(lo=1, integer=True, why="Euler steps of the action sampler"), "blind": FLAG,
        "normalizer": Free("statistics, checked by the normalizer"), "past_offset": POSITIVE_INT,
        "encoder_weights_sha256": Free("a hex digest, compared with the weights"),
        "training": Free("provenance for the model card, never read back"),
        "embodiment": Free("what the actions mean on the robot, for clients (control_hz > 0 checked by its flag)"),
    }

    encoder: str
    encoder_weights: str | None
    image_size: int | None
    encoder_contract_key: str
    text_encoder: str
    text_encoder_path: str | None
    views: list[str]
    state_dim: int
    action_dim: int
    chunk: int
    context_tubelets: int
    future_tubelets: int
    predictor: dict[str, Any]
    expert: dict[str, Any]
    euler_steps: int
    blind: bool
    normalizer: dict[str, Any]
    past_offset: int = PAST_OFFSET
    encoder_weights_sha256: str | None = None
    training: dict[str, Any] = field(default_factory=dict)
    embodiment: dict[str, Any] = field(default_factory=dict)

    # -- reading ---------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], source: str = "checkpoint") -> PolicyConfig:
        """The config of a world-action training checkpoint (``torch.load`` of a ``.ckpt``)."""
        meta, hp = ckpt.get(CKPT_KEY) or {}, ckpt.get("hyper_parameters") or {}
        if meta.get("stage") != "world_action":
            raise ValueError(f"{source}: a policy needs a world_action checkpoint, found stage {meta.get('stage')!r}")
        if not meta.get("normalizer"):
            raise ValueError(f"{source}: the checkpoint carries no normalization statistics (train with a datamodule)")
        norm = meta["normalizer"]
        enc = meta["encoder"]
        return cls(
            encoder=enc["name"], encoder_weights=enc.get("weights"), image_size=enc.get("image_size"),
            encoder_weights_sha256=enc.get("weights_sha256"),
            encoder_contract_key=enc["contract_key"], text_encoder=meta["text_encoder"]["name"],
            text_encoder_path=meta["text_encoder"].get("path"), views=list(meta["views"]),
            state_dim=int(hp["state_dim"]), action_dim=int(hp["action_dim"]), chunk=int(hp["chunk"]),
            context_tubelets=int(hp["context_tubelets"]), future_tubelets=int(hp["future_tubelets"]),
            predictor=_plain(hp.get("predictor")), expert=_plain(hp.get("expert")),
            euler_steps=int(hp["euler_steps"]), blind=bool(hp.get("blind", False)),
            normalizer={"mode": norm["_extra_state"]["mode"],
                        **{k: norm[k].tolist() for k in ("actions_low", "actions_high", "state_low", "state_high")}},
            training={"stage": meta["stage"], "global_step": ckpt.get("global_step"), "epoch": ckpt.get("epoch")},
        ).checked(source)  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> PolicyConfig:
        """Strict: a missing or an unknown field is an error naming it."""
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
        return cls(**body).checked(source)

    def checked(self, source: str) -> PolicyConfig:
        """Itself, once every field is within its declared range (``vjepa_wam.settings``); ``source`` names it."""
        check_settings(source, PolicyConfig, vars(self))
        return self

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, **dataclasses.asdict(self)}

    # -- building --------------------------------------------------------------------------------------
    def encoder_contract(self):
        from vjepa_wam.encoders import encoder_entry

        contract = encoder_entry(self.encoder).contract
        return contract if self.image_size is None else dataclasses.replace(contract, resolution=self.image_size)

    def build_model(self) -> WorldActionModel:
        from vjepa_wam.text import text_encoder_dim

        contract = self.encoder_contract()
        geometry = TokenGeometry(len(self.views), contract.grid, self.context_tubelets, self.future_tubelets)
        return WorldActionModel(
            contract.dim, text_encoder_dim(self.text_encoder), self.state_dim, self.action_dim, self.chunk, geometry,
            PredictorConfig(**self.predictor), ActionExpertConfig(**self.expert),
        )  # fmt: skip

    def build_encoder(self, device: str | torch.device = "cpu"):
        """The frozen encoder, rebuilt; its contract must be the one the policy was trained with."""
        from vjepa_wam.encoders import build_encoder
        from vjepa_wam.encoders.registry import encoder_entry, weights_identity

        if self.encoder_weights_sha256 is not None:
            found = weights_identity(self.encoder, self.encoder_weights)
            if found != self.encoder_weights_sha256:
                shipped = encoder_entry(self.encoder).default_weights
                where = self.encoder_weights or shipped or "its seeded init (no weights)"
                raise ValueError(
                    f"encoder {self.encoder!r}: {where} now has sha256 {found}, the policy was trained with "
                    f"{self.encoder_weights_sha256}: its latents would differ. Restore those weights (or retrain)"
                )
        overrides = {} if self.image_size is None else {"resolution": self.image_size}
        encoder = build_encoder(self.encoder, weights=self.encoder_weights, device=device, **overrides)
        if encoder.contract.key() != self.encoder_contract_key:
            raise ValueError(
                f"encoder {self.encoder!r} now has preprocessing contract {encoder.contract.key()}, the policy was "
                f"trained with {self.encoder_contract_key}: its latents would differ"
            )
        return encoder

    def build_text_encoder(self, device: str | torch.device = "cpu"):
        from vjepa_wam.text import build_text_encoder

        return build_text_encoder(self.text_encoder, self.text_encoder_path, device=device)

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
    from vjepa_wam.checkpoint_file import read_checkpoint

    ckpt = read_checkpoint(path, "--ckpt_path")
    config = PolicyConfig.from_checkpoint(ckpt, str(path))
    state = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    return config, state


def read_config(path: str | Path) -> PolicyConfig:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy config not found: {path}")
    return PolicyConfig.from_dict(read_json(path), str(path))


def check_run_config(config: PolicyConfig, run: dict[str, Any], source: str) -> PolicyConfig:
    """``config`` checked against a run's merged YAML (``--config`` files): every model setting the YAML names must
    be the checkpoint's (one clear error naming the field otherwise); the data's ``clip_offsets`` give the past
    frame's offset.  Returns the config with that offset."""
    model = (run.get("model") or {}).get("init_args") or {}
    ours = {"encoder": config.encoder, "text_encoder": config.text_encoder, "views": config.views,
            "state_dim": config.state_dim, "action_dim": config.action_dim, "chunk": config.chunk,
            "context_tubelets": config.context_tubelets, "future_tubelets": config.future_tubelets,
            "blind": config.blind}  # fmt: skip
    differ = [f"model.init_args.{k}: config {model[k]!r}, checkpoint {v!r}" for k, v in ours.items()
              if k in model and model[k] != v]
    if differ:
        raise ValueError(f"{source} does not describe this checkpoint: " + "; ".join(differ))
    offsets = ((run.get("data") or {}).get("init_args") or {}).get("clip_offsets")
    if offsets:
        if offsets[0] >= 0 or 0 not in offsets:
            raise ValueError(f"{source}: data.init_args.clip_offsets {offsets} has no past frame before 0")
        return dataclasses.replace(config, past_offset=-int(offsets[0]))
    return config
