"""The ``vjepa-wam`` command: LightningCLI (fit / validate / test / predict) plus ``info`` and ``encoders``.

``vjepa-wam fit --config configs/libero.yaml --ckpt_path X`` resumes exactly when X is a checkpoint of the
same stage, and initializes the predictor (fresh action expert, step 0) when X is a predictor-pretraining
checkpoint; anything else is one clear error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import yaml

from vjepa_wam.modules.base import CKPT_KEY

EXTRA_COMMANDS = ("info", "encoders")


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
              f"{'pretrained here: ' + r['description'] if r['pretrained'] else r['weight_format']}")


def _checkpoint_stage(path: str) -> str | None:
    import torch

    if not Path(path).is_file():
        raise FileNotFoundError(f"--ckpt_path: checkpoint not found: {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return (ckpt.get(CKPT_KEY) or {}).get("stage")


def _make_cli_class():
    from lightning.pytorch.cli import LightningCLI

    class VJepaCLI(LightningCLI):
        """LightningCLI with predictor transfer through ``--ckpt_path``."""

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
                self.model.init_predictor_from(ckpt)
                cfg["ckpt_path"] = None  # fresh optimizer and schedule at step 0
                return
            raise ValueError(
                f"--ckpt_path {ckpt}: a {stage!r} checkpoint cannot start a {self.model.stage!r} run "
                "(same stage resumes; predictor_pretraining initializes a world_action predictor)"
            )

    return VJepaCLI


def main(argv: list[str] | None = None) -> None:
    """Console entry point (``vjepa-wam``)."""
    run_cli(argv)


def run_cli(argv: list[str] | None = None):
    """Run the CLI; returns the LightningCLI object (None for ``info`` / ``encoders``)."""
    from_shell = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    if not argv or argv[0] in ("-h", "--help"):
        print("vjepa-wam {fit,validate,test,predict} (LightningCLI, below) | info --config C [--json] | "
              "encoders [--json]\n")
    if argv and argv[0] in EXTRA_COMMANDS:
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
        parser_kwargs={"default_env": False},
    )


if __name__ == "__main__":
    main()
