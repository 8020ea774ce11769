"""The ``vjepa-wam`` command: LightningCLI (fit / validate / test / predict) plus ``info`` and ``encoders``.

``vjepa-wam fit --config configs/libero.yaml --ckpt_path X`` resumes exactly when X is a checkpoint of the
same stage, and initializes the predictor (fresh action expert, step 0) when X is a predictor-pretraining
checkpoint; anything else is one clear error.

One place per fact: the model's settings are one object, ``model.init_args.wam``
(:class:`~vjepa_wam.models.config.WAMConfig`: the encoder identity, the text encoder, the views and their order, the
chunk, ...); the data section receives the same object through an argument link, so
``--model.init_args.wam.encoder NAME`` alone swaps the encoder everywhere.  A data-section ``wam`` (or one of the
model's fields written flat in either section, the layout before ``wam``) is refused before anything is built,
naming the key to use.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import yaml

from vjepa_wam.core.io import DataError
from vjepa_wam.modules.base import CKPT_KEY, WAM_SECTION

EXTRA_COMMANDS = ("info", "encoders", "serve", "export")


def wam_fields() -> tuple[str, ...]:
    import dataclasses

    from vjepa_wam.models.config import WAMConfig

    return tuple(f.name for f in dataclasses.fields(WAMConfig))


def _load_yaml_configs(paths: list[str]) -> dict:
    """Merge several YAML configs (later ones win, dicts merged recursively)."""

    def merge(a: dict, b: dict) -> dict:
        out = dict(a)
        for k, v in b.items():
            out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        return out

    cfg: dict = {}
    for p in paths:
        if not Path(p).is_file():
            raise FileNotFoundError(f"config file not found: {p}")
        cfg = merge(cfg, yaml.safe_load(Path(p).read_text()) or {})
    return cfg


def wam_of_configs(paths: list[str]):
    """The :class:`~vjepa_wam.models.config.WAMConfig` that the YAML configs (merged, later wins) give the model:
    their ``model.init_args.wam`` over the defaults."""
    from vjepa_wam.models.config import as_wam_config

    cfg = _load_yaml_configs([str(p) for p in paths])
    check_config_layout(cfg, " ".join(str(p) for p in paths))
    return as_wam_config(((cfg.get("model") or {}).get("init_args") or {}).get("wam"), f"{paths}: {WAM_SECTION}")


def build_module_from_config(paths: list[str], device: str = "meta"):
    """Instantiate the ``model`` section of the configs (on the meta device by default: no memory)."""
    import torch
    from jsonargparse import ArgumentParser

    from vjepa_wam.modules.base import StageModule

    model_cfg = _load_yaml_configs(paths).get("model")
    if model_cfg is None:
        raise ValueError(f"{paths}: no 'model' section")
    parser = ArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(StageModule, "model")
    cfg = parser.parse_object({"model": model_cfg})
    with torch.device(device):
        return parser.instantiate_classes(cfg).model


def count_info(paths: list[str]) -> dict:
    """Parameter and token counts of a configured model, built on the meta device."""
    from vjepa_wam.encoders import build_encoder
    from vjepa_wam.encoders.registry import parameter_count

    check_config_layout(_load_yaml_configs(paths), str(paths))
    module = build_module_from_config(paths)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    g = module.geometry
    predictor = module.model.predictor if hasattr(module, "model") else module.predictor
    expert = module.model.expert if hasattr(module, "model") else None
    enc = parameter_count(build_encoder(module.wam.encoder, device="meta"))
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return {
        "encoder": enc,
        "encoder_name": module.wam.encoder,
        "predictor": n(predictor),
        "action_expert": n(expert) if expert is not None else 0,
        "trainable": trainable,
        "total": trainable + enc,
        "context_tokens": g.context_tokens,
        "future_tokens": g.future_tokens if module.predictor_cfg.future_queries else 0,
        "action_tokens": expert.chunk if expert is not None else 0,
    }


def _info(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(prog="vjepa-wam info", description="Parameter and token counts (meta device).")
    ap.add_argument("--config", action="append", required=True, help="YAML config (repeatable, later wins)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    info = count_info(args.config)
    if args.json:
        print(json.dumps(info))
        return
    for k, v in info.items():
        shown = f"{v / 1e6:,.2f}M" if k in ("encoder", "predictor", "action_expert", "trainable", "total") else v
        print(f"{k:>16}: {shown}")


def _encoders(argv: list[str]) -> None:
    from vjepa_wam.encoders import describe_encoders

    ap = argparse.ArgumentParser(prog="vjepa-wam encoders", description="List the frozen visual encoder registry.")
    ap.add_argument("--json", action="store_true", help="print a JSON list")
    args = ap.parse_args(argv)
    rows = describe_encoders()
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'name':<22}{'family':<14}{'params':>12}{'dim':>6}  grid   frames  weights")
    for r in rows:
        print(f"{r['name']:<22}{r['family']:<14}{r['params'] / 1e6:>11.1f}M{r['dim']:>6}  "
              f"{r['grid'][0]}x{r['grid'][1]:<4} {str(r['frames_per_tubelet']):<7} "
              f"{'pretrained: ' + r['description'] if r['pretrained'] else r['weight_format']}")


def _deploy(command: str, argv: list[str]) -> None:
    """``serve`` (``vjepa_wam.serve.server``) or ``export`` (``vjepa_wam.policy.export``), given the ``--config``."""
    import importlib

    peek = argparse.ArgumentParser(add_help=False)
    peek.add_argument("--config", action="append")
    known, _ = peek.parse_known_args(argv)
    module = importlib.import_module("vjepa_wam.serve.server" if command == "serve" else "vjepa_wam.policy.export")
    try:
        module.main(argv, _load_yaml_configs(known.config) if known.config else None)
    except (ValueError, FileNotFoundError) as err:  # a bad input: one line, no traceback
        sys.exit(f"vjepa-wam {command}: error: {err}")


def _checkpoint_stage(path: str) -> str | None:
    from vjepa_wam.core.checkpoint_file import read_checkpoint

    return read_checkpoint(path, "--ckpt_path")[CKPT_KEY]["stage"]


def check_checkpoint_layout(path: str, checkpoint: dict) -> None:
    """Refuse a checkpoint (``checkpoint``, read from ``path``) whose hyper-parameters hold the model's settings flat
    (written before ``model.init_args.wam``): Lightning would re-apply them as arguments the stage module no longer
    takes."""
    hparams = checkpoint.get("hyper_parameters") or {}
    flat = [k for k in wam_fields() if k in hparams]
    if flat and "wam" not in hparams:
        raise ValueError(
            f"--ckpt_path {path}: written by an older vjepa_wam, whose checkpoints hold the model's settings flat "
            f"({', '.join(flat[:4])}{', ...' if len(flat) > 4 else ''}); this version keeps them in "
            "model.init_args.wam and cannot resume or validate it. Evaluate it with the version that wrote it, or "
            "train anew with this one."
        )


def _flag_value(args: list[str], i: int) -> tuple[str, str | None]:
    """(flag name, value) of ``args[i]`` in ``--name value`` or ``--name=value`` form."""
    name, eq, inline = args[i].partition("=")
    return name, inline if eq else (args[i + 1] if i + 1 < len(args) else None)


def check_config_layout(cfg: dict, where: str) -> None:
    """Refuse a model field written flat (``model.init_args.encoder``, the layout before ``wam``) or a data-section
    ``wam`` / model field (the data section follows the model's ``wam``), naming the key to use."""
    fields = wam_fields()
    if not _is_stage_module((cfg.get("model") or {}).get("class_path") if isinstance(cfg.get("model"), dict) else None):
        return
    model = ((cfg.get("model") or {}).get("init_args") or {}) if isinstance(cfg.get("model"), dict) else {}
    data = ((cfg.get("data") or {}).get("init_args") or {}) if isinstance(cfg.get("data"), dict) else {}
    flat = [k for k in fields if k in model]
    if flat:
        rest = f"; also move {flat[1:]}" if flat[1:] else ""
        raise ValueError(f"{where}: model.init_args.{flat[0]} is no longer a key: the model's settings live in "
                         f"{WAM_SECTION} (write {WAM_SECTION}.{flat[0]}{rest})")
    theirs = [k for k in ("wam", *fields) if k in data]
    if theirs:
        raise ValueError(f"{where}: data.init_args.{theirs[0]}: the data section follows the model's settings "
                         f"({WAM_SECTION}, linked): set {WAM_SECTION}"
                         f"{'' if theirs[0] == 'wam' else '.' + theirs[0]} instead, and drop data.init_args."
                         f"{theirs[0]}")


def _is_stage_module(class_path: str | None) -> bool:
    """Whether a ``model.class_path`` (None: not given, a fragment) names a stage module taking ``wam``."""
    if not class_path:
        return True
    from jsonargparse._util import import_object

    from vjepa_wam.modules.base import StageModule

    try:
        cls = import_object(class_path if "." in class_path else f"vjepa_wam.modules.{class_path}")
    except (ImportError, AttributeError, ValueError):
        return True  # jsonargparse names an unknown class itself
    return isinstance(cls, type) and issubclass(cls, StageModule)


def check_argument_layout(args: list[str]) -> None:
    """:func:`check_config_layout` over the ``--config`` files and the flags of a command line."""
    configs, class_path = [], None
    for i in range(len(args)):
        name, value = _flag_value(args, i)
        if name in ("-c", "--config") and value and Path(value).is_file():
            configs.append((yaml.safe_load(Path(value).read_text()) or {}, value))
            model = configs[-1][0].get("model")
            class_path = (model.get("class_path") if isinstance(model, dict) else None) or class_path
        elif name in ("--model", "--model.class_path") and value and not value.endswith((".yaml", ".yml")):
            class_path = value
    if not _is_stage_module(class_path):
        return
    for cfg, where in configs:
        cfg = dict(cfg, model={**cfg["model"], "class_path": None}) if isinstance(cfg.get("model"), dict) else cfg
        check_config_layout(cfg, where)
    for i in range(len(args)):
        name, value = _flag_value(args, i)
        for section in ("model", "data"):
            for prefix in (f"--{section}.init_args.", f"--{section}."):
                key = name[len(prefix):] if name.startswith(prefix) else ""
                if key.split(".")[0] in ("wam", *wam_fields()) and not (section == "model" and key.startswith("wam")):
                    check_config_layout({section: {"init_args": {key.split(".")[0]: value}}}, "the command line")


def _own_error(err: BaseException) -> BaseException | None:
    """The first exception in ``err``'s chain raised by this package's code (its innermost frame is ours)."""
    package = str(Path(__file__).resolve().parent)
    seen: BaseException | None = err
    while seen is not None:
        tb = seen.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        if tb is not None and str(Path(tb.tb_frame.f_code.co_filename).resolve()).startswith(package):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def _make_cli_class():
    from lightning.pytorch.cli import LightningCLI

    class VJepaCLI(LightningCLI):
        """LightningCLI with the data section linked to the model's and predictor transfer through ``--ckpt_path``."""

        def add_arguments_to_parser(self, parser) -> None:
            parser.link_arguments(WAM_SECTION, "data.init_args.wam", apply_on="parse")

        def parse_arguments(self, parser, args) -> None:
            raw = [str(a) for a in (sys.argv[1:] if args is None else args)]
            check_argument_layout(raw)
            super().parse_arguments(parser, args)

        def instantiate_classes(self) -> None:
            """A class's own error, not jsonargparse's list of the Union's subtypes that wraps it."""
            try:
                super().instantiate_classes()
            except ValueError as err:
                ours = _own_error(err)
                if ours is None or ours is err:
                    raise
                raise ours from None

        def _parse_ckpt_path(self) -> None:
            """Lightning re-applies a checkpoint's hyper-parameters; only for a same-stage resume."""
            sub = self.config.get("subcommand")
            ckpt = self.config[sub].get("ckpt_path") if sub else None
            if not ckpt:
                return
            from jsonargparse._util import import_object

            from vjepa_wam.core.checkpoint_file import allow_config_classes, read_checkpoint

            model_cls = import_object(self.config[sub].model.class_path)
            checkpoint = read_checkpoint(ckpt, "--ckpt_path")
            if checkpoint[CKPT_KEY]["stage"] == getattr(model_cls, "stage", None):
                check_checkpoint_layout(ckpt, checkpoint)
                allow_config_classes()  # Lightning reads it with weights_only
                super()._parse_ckpt_path()

        def before_fit(self) -> None:
            logger = self.trainer.logger
            if logger is not None and hasattr(logger.experiment, "add_text"):
                dumped = self.parser.dump(self.config, skip_none=False)
                logger.experiment.add_text("config", f"```yaml\n{dumped}\n```", global_step=0)
            cfg = self.config_init[self.subcommand]
            ckpt = cfg.get("ckpt_path")
            if not ckpt:
                return
            stage = _checkpoint_stage(ckpt)
            if stage == self.model.stage:
                return  # same stage: Lightning resumes weights, optimizer, scheduler, step and data position
            if stage == "predictor_pretraining" and hasattr(self.model, "init_predictor_from"):
                self.model.init_predictor_from(ckpt, field="--ckpt_path")
                cfg["ckpt_path"] = None  # fresh optimizer and schedule at step 0
                return
            raise ValueError(
                f"--ckpt_path {ckpt}: a {stage!r} checkpoint cannot start a {self.model.stage!r} run "
                "(same stage resumes; predictor_pretraining initializes a world_action predictor)"
            )

    return VJepaCLI


#: jsonargparse's lines that repeat what the others say (the Union's subtypes, the given value)
_PARSE_NOISE = re.compile(r"^(Does not validate against|Subtypes:|Errors:|- Expected a <class 'NoneType'>|Given value)")


def parse_error_line(message: str, subcommand: str = "fit") -> str:
    """jsonargparse's multi-line parse error as one line: the dotted key, what was wrong, the class it was for."""
    keys, classes, said = [], [], []
    for line in (ln.strip() for ln in message.splitlines()):
        if match := re.match(r'^Parser key "([^"]+)":$', line):
            keys.append(match.group(1))
        elif match := re.match(r"^- Problem with given class_path '([^']+)':$", line):
            classes.append(match.group(1))
            keys.append("init_args")
        elif line and not _PARSE_NOISE.match(line):
            said.append(re.sub(r"<class '([\w.]+)'>", r"\1", line.removeprefix("- ")))
    where = ".".join(keys)
    of = f" ({classes[-1]})" if classes else ""
    return (f"{where + ': ' if where else ''}{'; '.join(said) or message.strip()}{of}: "
            f"`vjepa-wam {subcommand} --help` lists the options and their types")


def main(argv: list[str] | None = None) -> None:
    """Console entry point (``vjepa-wam``).

    A bad setting (a config value out of its declared range, a misspelled key, a value of the wrong type, a
    contradiction between sections) is one line naming the field and the fix, exit status 2; a file that is not
    what it claims to be (``vjepa_wam.core.io.DataError``: a checkpoint, a manifest) is one line naming the file,
    exit status 1.  ``VJEPA_WAM_TRACEBACK=1`` shows the whole traceback instead.
    """
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    if os.environ.get("VJEPA_WAM_TRACEBACK") == "1":
        run_cli(argv)
        return
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        run_cli(argv)
    except DataError as err:
        _exit(str(err), 1)
    except (ValueError, FileNotFoundError) as err:
        _exit(str(err), 2)
    except argparse.ArgumentError as err:
        _exit(parse_error_line(str(err), args[0] if args else "fit"), 2)
    except MisconfigurationException as err:  # Lightning's own check of a trainer setting
        _exit(f"trainer: {err}", 2)


def _exit(message: str, status: int) -> None:
    print(f"vjepa-wam: error: {message}\n(VJEPA_WAM_TRACEBACK=1 shows the traceback)", file=sys.stderr)
    raise SystemExit(status) from None


def run_cli(argv: list[str] | None = None):
    """Run the CLI; returns the LightningCLI object (None for ``info`` / ``encoders``)."""
    from_shell = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    if not argv or argv[0] in ("-h", "--help"):
        print("vjepa-wam {fit,validate,test,predict} (LightningCLI, below) | info --config C [--json] | "
              "encoders [--json] | serve (--ckpt_path X | --model DIR) | export --ckpt_path X --out DIR\n")
    if argv and argv[0] in EXTRA_COMMANDS:
        if argv[0] in ("serve", "export"):
            _deploy(argv[0], argv[1:])
            return
        {"info": _info, "encoders": _encoders}[argv[0]](argv[1:])
        return
    from lightning import LightningDataModule, LightningModule

    cli_cls = _make_cli_class()
    return cli_cls(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        args=None if from_shell else argv,
        save_config_kwargs={"overwrite": True},
        # parse errors raise (main() prints them as one line) instead of printing the whole usage
        parser_kwargs={"default_env": False, "exit_on_error": False,
                       **{sub: {"exit_on_error": False} for sub in ("fit", "validate", "test", "predict")}},
    )


if __name__ == "__main__":
    main()
