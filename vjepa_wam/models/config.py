"""The model's settings in one object: :class:`WAMConfig`.

Everything that describes the trained network and what it reads (the frozen encoder and its input size, the text
encoder, the cameras in model order, the state / action widths, the chunk, the token layout, the predictor and the
action expert, the sampler's Euler steps, the blind control) is a field here and nowhere else.  The stage modules
take it as ``model.init_args.wam``; the datamodules receive the same object (linked by ``vjepa-wam``); a checkpoint
records it whole (``checkpoint["vjepa_wam"]["wam"]``); the policy config of an export composes it; the benchmarks,
the demo and the sweeps build their model through it.  The encoder contract with the image-size override
(:meth:`WAMConfig.encoder_contract`) and the construction of :class:`WorldActionModel` (:meth:`WAMConfig.build_model`)
happen here only.

Defaults are the paper's LIBERO recipe (appendix B): V-JEPA 2.1 ViT-L, T5 v1.1 XXL, the agent view and the wrist
camera, 8-d state, 7-d actions, chunks of 32, one context and four future tubelets, 10 Euler steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from vjepa_wam.core.checkpoint_file import allow
from vjepa_wam.models.action_expert import ActionExpertConfig
from vjepa_wam.models.predictor import FuturePredictor, PredictorConfig, TokenGeometry
from vjepa_wam.models.wam import WorldActionModel
from vjepa_wam.core.settings import FLAG, POSITIVE_INT, Free, Nested, Range, Setting, check_settings

#: LIBERO's cameras, in the model order of the paper's runs
DEFAULT_VIEWS = ("agentview", "wrist")


@dataclass
class WAMConfig:
    """The world-action model's settings (see the module docstring).

    Args:
        encoder: frozen visual encoder registry name (``vjepa-wam encoders`` lists them).
        encoder_weights: local path (or hub id) of the encoder weights; None: the entry's default (random init for
            the tiny entries).
        image_size: encoder input side in pixels (e.g. 256 for DROID); None: the entry's default.
        text_encoder: frozen text encoder registry name.
        text_encoder_path: local path (or hub id) of the text encoder weights; None: the entry's default.
        views: camera names in model order (view embeddings are matched by these names on transfer).
        state_dim: proprioceptive state dims.
        action_dim: action dims (unused by predictor pretraining).
        chunk: action-chunk length (unused by predictor pretraining).
        context_tubelets: observed tubelets per view (1: frames t-4 and t).
        future_tubelets: predicted tubelets per view.
        predictor: future-predictor hyper-parameters.
        expert: action-expert hyper-parameters (unused by predictor pretraining).
        euler_steps: Euler steps of the action sampler (10 in the paper, dt = 1 / euler_steps).
        blind: zero every visual latent (the blind control of ``make demo-blind``; the encoder is not run).
    """

    SETTINGS: ClassVar[dict[str, Setting]] = {
        "encoder": Free("a registry name: the encoder registry refuses an unknown one, suggesting the closest"),
        "encoder_weights": Free("a path or hub id: strict-loaded at setup, a bad file names this field"),
        "image_size": Range(lo=1, integer=True, optional=True, why="encoder input side in pixels; null: the entry's"),
        "text_encoder": Free("a registry name: the text-encoder registry refuses an unknown one"),
        "text_encoder_path": Free("a path or hub id, read by the text encoder"),
        "views": Free("camera names: compared with the dataset's stored views at setup"),
        "state_dim": POSITIVE_INT,
        "action_dim": POSITIVE_INT,
        "chunk": POSITIVE_INT,
        "context_tubelets": POSITIVE_INT,
        "future_tubelets": POSITIVE_INT,
        "predictor": Nested(PredictorConfig),
        "expert": Nested(ActionExpertConfig),
        "euler_steps": Range(lo=1, integer=True, why="Euler steps of the action sampler, 10 in the paper"),
        "blind": FLAG,
    }

    encoder: str = "vjepa2_1_vitl16"
    encoder_weights: str | None = None
    image_size: int | None = None
    text_encoder: str = "t5_v1_1_xxl"
    text_encoder_path: str | None = None
    views: list[str] = field(default_factory=lambda: list(DEFAULT_VIEWS))
    state_dim: int = 8
    action_dim: int = 7
    chunk: int = 32
    context_tubelets: int = 1
    future_tubelets: int = 4
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    expert: ActionExpertConfig = field(default_factory=ActionExpertConfig)
    euler_steps: int = 10
    blind: bool = False

    def __post_init__(self) -> None:
        # YAML / JSON give the nested configs as mappings and the views as any sequence
        if isinstance(self.predictor, dict):
            self.predictor = PredictorConfig(**self.predictor)
        if isinstance(self.expert, dict):
            self.expert = ActionExpertConfig(**self.expert)
        self.views = list(self.views)

    # -- checking and (de)serializing ----------------------------------------------------------------
    def checked(self, section: str = "model.init_args.wam") -> WAMConfig:
        """Itself, once every field is within its declared range; ``section`` prefixes the field in the error."""
        check_settings(section, WAMConfig, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        if not self.views or not all(isinstance(v, str) and v for v in self.views):
            raise ValueError(f"{section}.views {self.views!r}: expected a list of camera names, in model order")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain values (JSON- and checkpoint-safe): nested configs as dicts."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "model config") -> WAMConfig:
        """Strict: an unknown or a missing field (top level, predictor, expert) is one error naming it."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a mapping of the WAMConfig fields, got {type(data).__name__}")
        _strict_fields(cls, data, source)
        for name, sub in (("predictor", PredictorConfig), ("expert", ActionExpertConfig)):
            _strict_fields(sub, data[name], f"{source}.{name}")
        return cls(**data).checked(source)

    # -- derived facts (the ONE place each is worked out) -------------------------------------------
    def encoder_contract(self):
        """The frozen encoder's preprocessing contract, with ``image_size`` applied (the grid follows)."""
        from vjepa_wam.encoders import encoder_entry

        contract = encoder_entry(self.encoder).contract
        return contract if self.image_size is None else dataclasses.replace(contract, resolution=int(self.image_size))

    def encoder_overrides(self) -> dict[str, int]:
        """``build_encoder`` keyword overrides that give :meth:`encoder_contract`."""
        return {} if self.image_size is None else {"resolution": int(self.image_size)}

    def build_encoder(self, device: str = "cpu"):
        """The frozen encoder (``encoder_weights`` strictly loaded, ``image_size`` applied)."""
        from vjepa_wam.encoders import build_encoder

        return build_encoder(self.encoder, weights=self.encoder_weights, device=device, **self.encoder_overrides())

    def text_dim(self) -> int:
        from vjepa_wam.text import text_encoder_dim

        return text_encoder_dim(self.text_encoder)

    def geometry(self) -> TokenGeometry:
        return TokenGeometry(len(self.views), self.encoder_contract().grid, self.context_tubelets, self.future_tubelets)

    def build_predictor(self) -> FuturePredictor:
        """The future predictor alone (predictor pretraining)."""
        return FuturePredictor(self.encoder_contract().dim, self.text_dim(), self.state_dim, self.geometry(),
                               self.predictor)

    def build_model(self) -> WorldActionModel:
        """The world-action model (predictor + action expert), freshly initialized."""
        return WorldActionModel(self.encoder_contract().dim, self.text_dim(), self.state_dim, self.action_dim,
                                self.chunk, self.geometry(), self.predictor, self.expert)


def as_wam_config(value: WAMConfig | dict | None, section: str) -> WAMConfig:
    """``value`` as a checked :class:`WAMConfig`: None gives the defaults; a mapping (a checkpoint's hyper-parameters
    written as plain values) its fields, an unknown one named with ``section``."""
    if value is None:
        value = WAMConfig()
    elif isinstance(value, dict):
        names = {f.name for f in dataclasses.fields(WAMConfig)}
        unknown = sorted(set(value) - names)
        if unknown:
            raise ValueError(f"{section}: unknown fields {unknown} (the fields are {sorted(names)})")
        value = WAMConfig(**value)
    if not isinstance(value, WAMConfig):
        raise ValueError(f"{section}: expected the model's settings (a WAMConfig), got {type(value).__name__}")
    return value.checked(section)


def _strict_fields(cls: type, data: Any, source: str) -> None:
    if dataclasses.is_dataclass(data):
        return
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a mapping of the {cls.__name__} fields, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        raise ValueError(f"{source}: unknown fields {unknown}, missing fields {missing} (of {cls.__name__})")


allow(WAMConfig, PredictorConfig, ActionExpertConfig)  # a stage module's hyper-parameters hold them in checkpoints
