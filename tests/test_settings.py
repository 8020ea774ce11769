"""Every setting has a declared range (or a reason it has none), and out-of-range values stop at construction."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import pkgutil

import lightning as L
import pytest

from vjepa_wam.core.settings import Free, Nested, OneOf, Range, SettingError, check_settings, declared

#: the packages whose classes users configure (simulators are configured through RolloutEvaluation's fields)
PACKAGES = ("vjepa_wam.modules", "vjepa_wam.data", "vjepa_wam.callbacks", "vjepa_wam.control", "vjepa_wam.serve",
            "vjepa_wam.models", "data_prep.testing", "experiments.pretraining")
CONFIGURED = (L.LightningModule, L.LightningDataModule, L.Callback)
#: ``*Config`` dataclasses that no user sets, and why
INTERNAL = {"StreamConfig": "built by WAMDataModule from its own checked arguments"}
#: arguments a subclass sets itself, whatever is passed
FORCED = {("PretrainDataModule", "with_actions"): "always False: pretraining has no actions"}


def _modules():
    for name in PACKAGES:
        module = importlib.import_module(name)
        yield module
        for info in pkgutil.walk_packages(getattr(module, "__path__", []), prefix=f"{name}."):
            yield importlib.import_module(info.name)


def config_classes() -> list[type]:
    """Our LightningModules, datamodules and callbacks, and every ``*Config`` dataclass, found by walking."""
    found: dict[str, type] = {}
    for module in _modules():
        for obj in vars(module).values():
            ours = inspect.isclass(obj) and obj.__module__.startswith(("vjepa_wam", "data_prep", "experiments"))
            if ours and (issubclass(obj, CONFIGURED) or (dataclasses.is_dataclass(obj) and obj.__name__.endswith(
                    "Config"))):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    assert set(INTERNAL) <= {c.__name__ for c in found.values()}, "an INTERNAL entry names no class"
    found = {k: c for k, c in found.items() if c.__name__ not in INTERNAL}
    return [found[k] for k in sorted(found)]


def fields(cls: type) -> dict[str, inspect.Parameter | dataclasses.Field]:
    """Constructor arguments of ``cls`` and of its bases in our packages (``**kwargs`` passes them on)."""
    if dataclasses.is_dataclass(cls):
        return {f.name: f for f in dataclasses.fields(cls)}
    out: dict = {}
    for klass in reversed(cls.__mro__):
        if klass.__module__.startswith(("vjepa_wam", "data_prep", "experiments")) and "__init__" in vars(klass):
            for p in inspect.signature(klass.__init__).parameters.values():
                if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                    out[p.name] = p
    return out


def default(field) -> object:
    if isinstance(field, dataclasses.Field):
        if field.default is not dataclasses.MISSING:
            return field.default
        return field.default_factory() if field.default_factory is not dataclasses.MISSING else inspect.Parameter.empty
    return field.default


CLASSES = config_classes()


def test_the_walk_finds_the_configured_classes():
    names = {c.__name__ for c in CLASSES}
    assert {"WorldActionTraining", "PredictorPretraining", "EncoderPretraining", "JointDataModule",
            "TinySyntheticDataModule", "VideoCorpusDataModule", "RolloutEvaluation", "TimeBudget", "PredictorConfig",
            "ActionExpertConfig", "ControlConfig", "OneEuroConfig", "PolicyConfig", "WAMConfig"} <= names


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_field_has_a_declared_range_or_a_reason(cls):
    settings = declared(cls)
    missing = sorted(set(fields(cls)) - set(settings))
    assert not missing, f"{cls.__name__}: no SETTINGS entry for {missing}"
    stale = sorted(set(settings) - set(fields(cls)))
    assert not stale, f"{cls.__name__}: SETTINGS entries for no field: {stale}"
    for name, setting in settings.items():
        assert isinstance(setting, (Range, OneOf, Nested, Free)), (cls.__name__, name)
        if isinstance(setting, Free):
            assert len(setting.reason) > 10, f"{cls.__name__}.{name}: say why it has no range"
        if isinstance(setting, Nested):
            assert setting.cls in CLASSES, f"{cls.__name__}.{name}: nested {setting.cls} is not walked"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_default_is_within_its_range(cls):
    values = {name: default(f) for name, f in fields(cls).items() if default(f) is not inspect.Parameter.empty}
    check_settings(cls.__name__, cls, values)


def _outside(setting: Range) -> object:
    """A value just outside the range (or nan for an unbounded one)."""
    if setting.lo is not None:
        return setting.lo - (0 if setting.lo_open else 1)
    return setting.hi + (0 if setting.hi_open else 1) if setting.hi is not None else math.nan


#: required arguments of the classes that have some, so that they can be built with one bad value each
REQUIRED = {"TimeBudget": {"seconds": 1.0, "dirpath": "ckpt"}, "WAMDataModule": {"root": "data/root"},
            "JointDataModule": {"root": "data/root"}, "PretrainDataModule": {"root": "data/root"},
            "TinySyntheticDataModule": {"root": "data/root"}}
#: checked by their owners (the stage modules, PolicyConfig.checked), not when built alone
CHECKED_BY_OWNER = ("PredictorConfig", "ActionExpertConfig", "PolicyConfig", "WAMConfig")
CASES = [(cls, name, s) for cls in CLASSES if cls.__name__ not in CHECKED_BY_OWNER
         for name, s in declared(cls).items()
         if isinstance(s, (Range, OneOf)) and name in fields(cls) and (cls.__name__, name) not in FORCED]


@pytest.mark.parametrize("cls,name,setting", CASES, ids=[f"{c.__name__}.{n}" for c, n, _ in CASES])
def test_an_out_of_range_value_stops_construction_naming_the_field(cls, name, setting, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = _outside(setting) if isinstance(setting, Range) else "no-such-choice"
    kwargs = {**REQUIRED.get(cls.__name__, {}), name: bad}
    if cls.__name__ == "EncoderPretraining":
        kwargs.setdefault("encoder", "vjepa2_1_tiny_p16")
    with pytest.raises(SettingError, match=rf"\.{name} {bad!r}: expected "):
        cls(**kwargs)


def test_nested_fields_are_named_by_their_path():
    from vjepa_wam.models import PredictorConfig
    from vjepa_wam.modules import WorldActionTraining

    from vjepa_wam.models.config import WAMConfig

    tiny = {"encoder": "vjepa2_1_tiny", "text_encoder": "tiny_text"}
    with pytest.raises(SettingError, match=r"^model\.init_args\.wam\.predictor\.depth 0: expected an integer >= 1"):
        WorldActionTraining(wam=WAMConfig(**tiny, predictor=PredictorConfig(depth=0)))
    with pytest.raises(SettingError, match=r"^model\.init_args\.wam\.euler_steps -3: expected an integer >= 1 \(Eul"):
        WorldActionTraining(wam=WAMConfig(**tiny, euler_steps=-3))
