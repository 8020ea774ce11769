"""A datamodule over a tiny synthetic LIBERO-layout dataset that writes itself on first use.

``prepare_data`` runs the project's own pipeline (:func:`data_prep.synthetic.prepare_tiny_libero`: original-layout
LIBERO HDF5 -> shards -> stats -> text embeddings -> latent cache) when ``root`` holds no manifest, so the tiny
configs (``configs/tiny/``) train from a fresh clone with nothing downloaded.  Everything after that is the real
:class:`~vjepa_wam.data.datamodules.WAMDataModule`.  It lives with the converter tools it runs: ``vjepa_wam``
imports nothing of ``data_prep``.
"""

from __future__ import annotations

from data_prep.synthetic import prepare_tiny_libero
from vjepa_wam.data.datamodules import WAMDataModule


class TinySyntheticDataModule(WAMDataModule):
    """:class:`WAMDataModule` whose dataset is synthesized at ``root`` when missing.

    Args:
        n_files: LIBERO HDF5 files (one instruction each).
        n_demos: demonstrations per file.
        episode_length: frames per demonstration.
        source_image_size: side of the synthetic camera images.
        **kwargs: :class:`WAMDataModule` arguments (``root`` must end in ``/root``: sources go beside it).
    """

    def __init__(
        self, n_files: int = 2, n_demos: int = 2, episode_length: int = 24, source_image_size: int = 32, **kwargs
    ) -> None:
        super().__init__(**kwargs)
        if self.root.name != "root":
            raise ValueError(f"TinySyntheticDataModule root must end in '/root' (got {self.root})")
        self.synthetic = dict(n_files=n_files, n_demos=n_demos, T=episode_length, image_size=source_image_size)

    def prepare_data(self) -> None:
        if (self.root / "manifest.json").is_file():
            return
        prepare_tiny_libero(
            self.root.parent, encoder=self.encoder, text_encoder=self.text_encoder, chunk=self.spec.chunk or 8,
            stride=self.spec.decision_stride, **self.synthetic,
        )
