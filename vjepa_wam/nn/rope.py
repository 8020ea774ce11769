"""3D rotary position embeddings over (tubelet, row, column) and the latent token grid.

The head dim ``d`` is split into three equal even slices of ``2 * ((d // 3) // 2)`` channels (20 for
d = 64) that rotate with the tubelet index, the row and the column; the remaining channels are left
unrotated (docs/reference.md "Predictor").  Within a slice of ``s`` channels the frequencies are
``1 / 10000 ** (j / (s / 2))``, j = 0 .. s/2 - 1.  Rows and columns are rescaled to a canonical grid
(``pos * (G - 1) / (n - 1)``) so a 14x14 and a 16x16 grid span the same angles.

Two pairings of channels exist in the V-JEPA family and both are provided:
    * ``"interleaved"``: channels (2i, 2i+1) form a rotation pair and share frequency i (V-JEPA 2.1,
      and this package's predictor);
    * ``"vjepa2"``: channels (2i, 2i+1) are rotated as a pair but the cos/sin tables are tiled
      ``[f_0..f_{s/2-1}, f_0..f_{s/2-1}]`` (the older V-JEPA 2 encoder; needed to load its weights).

Shapes: x_BhNd (batch, heads, tokens, head dim), coords_N3 float (tubelet, row, column).
"""

from __future__ import annotations

import torch


def rope_slice_dim(head_dim: int) -> int:
    """Channels per rotated axis: three equal even slices of the head dim."""
    return 2 * ((head_dim // 3) // 2)


def rope_tables(
    coords_N3: torch.Tensor, head_dim: int, pairing: str = "interleaved"
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos / sin tables (N, 3 s) of the three rotated slices (s = ``rope_slice_dim(head_dim)``), fp32.

    Modules with a fixed token layout compute them once (a buffer) and call :func:`apply_rope`.
    """
    s = rope_slice_dim(head_dim)
    omega = 1.0 / 10000 ** (torch.arange(s // 2, device=coords_N3.device, dtype=torch.float32) / (s / 2))
    freq_N3f = coords_N3.to(torch.float32)[:, :, None] * omega  # (N, 3, s/2)
    if pairing == "interleaved":
        expand = lambda t: t.repeat_interleave(2, -1)  # noqa: E731
    elif pairing == "vjepa2":
        expand = lambda t: t.repeat(1, 1, 2)  # noqa: E731
    else:
        raise ValueError(f"unknown RoPE pairing {pairing!r}; expected 'interleaved' or 'vjepa2'")
    return expand(freq_N3f.cos()).flatten(1), expand(freq_N3f.sin()).flatten(1)


def apply_rope(x_BhNd: torch.Tensor, cos_NR: torch.Tensor, sin_NR: torch.Tensor) -> torch.Tensor:
    """Rotate the first R = 3 s channels of queries/keys with precomputed tables; the rest stay unrotated."""
    r = cos_NR.shape[-1]
    head, tail = x_BhNd[..., :r].float(), x_BhNd[..., r:]
    x1, x2 = head.unflatten(-1, (-1, 2)).unbind(-1)
    rotated = torch.stack((-x2, x1), dim=-1).flatten(-2)
    out = (head * cos_NR + rotated * sin_NR).to(x_BhNd.dtype)
    return torch.cat([out, tail], dim=-1) if tail.shape[-1] else out


def apply_rope_3d(x_BhNd: torch.Tensor, coords_N3: torch.Tensor, pairing: str = "interleaved") -> torch.Tensor:
    """Apply 3D RoPE to queries or keys; channels past the three slices stay unrotated."""
    return apply_rope(x_BhNd, *rope_tables(coords_N3, x_BhNd.shape[-1], pairing))


def grid_coords(
    tubelets: range | list[int], views: int, grid: tuple[int, int], canonical_grid: int | None
) -> torch.Tensor:
    """Coordinates (tubelet, row, column) of tokens ordered (tubelet, view, row, column): (N, 3).

    Coordinates are local to each view (every view repeats the same grid).  Rows and columns are
    rescaled to ``canonical_grid`` when given.
    """
    h, w = grid
    rows = torch.arange(h, dtype=torch.float32)
    cols = torch.arange(w, dtype=torch.float32)
    if canonical_grid is not None:
        rows = rows * ((canonical_grid - 1) / max(h - 1, 1))
        cols = cols * ((canonical_grid - 1) / max(w - 1, 1))
    t_idx = torch.as_tensor(list(tubelets), dtype=torch.float32)
    t, _, r, c = torch.meshgrid(t_idx, torch.arange(views, dtype=torch.float32), rows, cols, indexing="ij")
    return torch.stack([t.flatten(), r.flatten(), c.flatten()], dim=-1)


def view_index(tubelets: int, views: int, grid: tuple[int, int]) -> torch.Tensor:
    """View id of every token ordered (tubelet, view, row, column): (N,) long."""
    h, w = grid
    return torch.arange(views).repeat_interleave(h * w).repeat(tubelets)
