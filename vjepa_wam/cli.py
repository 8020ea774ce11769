"""The ``vjepa-wam`` command: LightningCLI (fit / validate / test / predict) plus ``info`` and ``encoders``.

``vjepa-wam fit --config configs/libero.yaml --ckpt_path X`` resumes exactly when X is a checkpoint of the
same stage, and initializes the predictor (fresh action expert, step 0) when X is a predictor-pretraining
checkpoint; anything else is one clear error.

One place per fact: the model section owns the encoder identity (name, weights, image size), the text encoder, the
views and their order and the chunk; the data section follows them through argument links (:data:`LINKED`), so
``--model.init_args.encoder NAME`` alone swaps the encoder everywhere.  A data-section value for a linked field that
differs from the model's is refused before anything is built (the link would otherwise replace it silently).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import yaml

from vjepa_wam.modules.base import CKPT_KEY
from vjepa_wam.io import DataError

EXTRA_COMMANDS = ("info", "encoders", "serve", "export")
#: model.init_args fields that data.init_args follows (the data section never sets them itself)
LINKED = ("encoder", "encoder_weights", "image_size", "text_encoder", "views", "chunk")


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

    module = build_module_from_config(paths)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    g = module.geometry
    predictor = module.model.predictor if hasattr(module, "model") else module.predictor
    expert = module.model.expert if hasattr(module, "model") else None
    enc = parameter_count(build_encoder(module.hparams.encoder, device="meta"))
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return {
        "encoder": enc,
        "encoder_name": module.hparams.encoder,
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
    from vjepa_wam.checkpoint_file import read_checkpoint

    return read_checkpoint(path, "--ckpt_path")[CKPT_KEY]["stage"]


def _flag_value(args: list[str], i: int) -> tuple[str, str | None]:
    """(flag name, value) of ``args[i]`` in ``--name value`` or ``--name=value`` form."""
    name, eq, inline = args[i].partition("=")
    return name, inline if eq else (args[i + 1] if i + 1 < len(args) else None)


def data_section_links(args: list[str]) -> dict[str, tuple[object, str]]:
    """Linked fields that the configs or flags in ``args`` set in the data section: field -> (value, where)."""
    given: dict[str, tuple[object, str]] = {}
    for i, arg in enumerate(args):
        name, value = _flag_value(args, i)
        if name in ("-c", "--config") and value and Path(value).is_file():
            init = ((yaml.safe_load(Path(value).read_text()) or {}).get("data") or {}).get("init_args") or {}
            given |= {k: (init[k], value) for k in LINKED if k in init}
        for prefix in ("--data.init_args.", "--data."):
            if arg.startswith(prefix) and name[len(prefix):] in LINKED and value is not None:
                given[name[len(prefix):]] = (yaml.safe_load(value), "the command line")
    return given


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

    from vjepa_wam.modules.base import model_views

    class VJepaCLI(LightningCLI):
        """LightningCLI with the data section linked to the model's and predictor transfer through ``--ckpt_path``."""

        def add_arguments_to_parser(self, parser) -> None:
            for key in LINKED:
                compute = {"compute_fn": model_views} if key == "views" else {}
                parser.link_arguments(f"model.init_args.{key}", f"data.init_args.{key}", apply_on="parse", **compute)

        def parse_arguments(self, parser, args) -> None:
            self._raw_args = [str(a) for a in (sys.argv[1:] if args is None else args)]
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

        def before_instantiate_classes(self) -> None:
            """Refuse a data-section value for a linked field that differs from the model's (it would be replaced)."""
            cfg = self.config[self.subcommand] if self.subcommand else self.config
            model_args = cfg.model.get("init_args") or {}
            for key, (value, where) in data_section_links(getattr(self, "_raw_args", [])).items():
                ours = model_views(model_args.get("views")) if key == "views" else model_args.get(key)
                theirs = model_views(value) if key == "views" else value
                if key in model_args and theirs != ours:
                    raise ValueError(
                        f"data.init_args.{key} {value!r} ({where}) differs from model.init_args.{key} {ours!r}: the "
                        f"data section follows the model section; set --model.init_args.{key} instead, and drop "
                        f"data.init_args.{key}"
                    )

        def _parse_ckpt_path(self) -> None:
            """Lightning re-applies a checkpoint's hyper-parameters; only for a same-stage resume."""
            sub = self.config.get("subcommand")
            ckpt = self.config[sub].get("ckpt_path") if sub else None
            if not ckpt:
                return
            from jsonargparse._util import import_object

            model_cls = import_object(self.config[sub].model.class_path)
            if _checkpoint_stage(ckpt) == getattr(model_cls, "stage", None):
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
    what it claims to be (``vjepa_wam.io.DataError``: a checkpoint, a manifest) is one line naming the file,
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
