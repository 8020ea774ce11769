"""Reading a training checkpoint the user points at: one check that it is what it claims to be, then the load.

``fit`` / ``validate`` / ``test`` (``--ckpt_path``), ``init_predictor_from``, ``serve`` and ``export`` read a
checkpoint through :func:`read_checkpoint`.  A Lightning checkpoint is a zip archive (``torch.save``'s format), so
a text file, random bytes, an empty file and a directory are told apart from a truncated archive (its central
directory, at the end, is missing) before anything is unpickled; the load itself runs with ``weights_only=True``
and an allow-list of our config classes (no code runs from the file), and the result must carry the
``vjepa_wam`` entry the training stages write.  Each problem is one :class:`~vjepa_wam.core.io.DataError` line
naming the field and the file.
"""

from __future__ import annotations

import importlib
import pathlib
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

from vjepa_wam.core.io import DataError

CKPT_KEY = "vjepa_wam"  # the entry the training stages write (``vjepa_wam.modules.base.on_save_checkpoint``)
ZIP_MAGIC = b"PK\x03\x04"


#: the classes a checkpoint's hyper-parameters may hold (a stage module built in Python keeps its config objects)
_ALLOWED: set[type] = {pathlib.PosixPath, pathlib.WindowsPath}
#: the modules that define checkpointed config classes; each calls :func:`allow` at import.  Imported by name before
#: a read, so a checkpoint read first in a process (``vjepa-wam serve``, ``vjepa-wam-prep latents --ckpt``) finds
#: them allowed; this module itself imports nothing above it.
CONFIG_MODULES = ("vjepa_wam.models.config", "vjepa_wam.control.config")


def allow(*classes: type) -> None:
    """Registers ``classes`` as loadable from a checkpoint (called by the module that defines them)."""
    _ALLOWED.update(classes)


def allowed_globals() -> list[type]:
    """Classes a checkpoint's hyper-parameters may hold, once their modules are imported (sorted by name)."""
    for module in CONFIG_MODULES:
        importlib.import_module(module)
    return sorted(_ALLOWED, key=lambda c: f"{c.__module__}.{c.__qualname__}")


def allow_config_classes() -> None:
    """Allows :func:`allowed_globals` for every ``weights_only`` read in this process (ours and Lightning's).

    Process-wide on purpose: ``torch.serialization.safe_globals`` as a context removes its classes on exit, even
    ones another caller had allowed before, which made a later Lightning read of the same checkpoint fail.
    """
    import torch

    torch.serialization.add_safe_globals(allowed_globals())


def _not_an_archive(path: Path, head: bytes) -> str:
    if not head:
        return "an empty file"
    try:
        head.decode("utf-8")
        return "a text file"
    except UnicodeDecodeError:
        return "binary data without a zip archive header"


def read_checkpoint(path: str | Path, field: str = "--ckpt_path") -> dict[str, Any]:
    """The checkpoint at ``path`` (a dict with ``state_dict`` and the ``vjepa_wam`` entry), or one clear error.

    Raises:
        FileNotFoundError: nothing at ``path``.
        DataError: a directory, a file that is no checkpoint, a truncated or damaged one, one not written by a
            ``vjepa_wam`` training stage.
    """
    import torch

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{field} {path}: checkpoint not found")
    if not path.is_file():
        raise DataError(f"{field} {path}: a directory, not a checkpoint file (name its .ckpt: checkpoints/last.ckpt)")
    with open(path, "rb") as f:
        head = f.read(512)
    if not head.startswith(ZIP_MAGIC):
        raise DataError(f"{field} {path}: {_not_an_archive(path, head)}, not a checkpoint written by `vjepa-wam fit`")
    if not zipfile.is_zipfile(path):
        raise DataError(f"{field} {path}: truncated ({path.stat().st_size} bytes, the archive's directory at its end "
                        "is missing): copy it again, or use an earlier checkpoint")
    try:
        allow_config_classes()
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f"{found.group(1)} objects" if found else str(err).splitlines()[0]
        raise DataError(f"{field} {path}: holds objects no checkpoint of ours does ({what}, which only running code "
                        "could rebuild): not loaded; export it with `vjepa-wam export` where the file is trusted and "
                        "serve the export (--model)") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile) as err:
        raise DataError(f"{field} {path}: damaged ({str(err).splitlines()[0]}): copy it again, or use an earlier "
                        "checkpoint") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise DataError(f"{field} {path}: a torch file but not a Lightning checkpoint (no state_dict)")
    if not isinstance(ckpt.get(CKPT_KEY), dict) or "stage" not in ckpt[CKPT_KEY]:
        raise DataError(f"{field} {path}: a Lightning checkpoint without the '{CKPT_KEY}' entry: not written by a "
                        "vjepa_wam training stage")
    return ckpt
