"""Optimized action-prediction core for deployment (paper Sec. 4.5, appendix "Action-Prediction Inference
Profiling Protocol").

One decision = frozen-encoder context pass + one predictor pass + ``steps`` Euler steps of the action expert,
with the text embedding of the instruction cached and sensor I/O (decoding, resizing, normalization,
host-to-device copies) outside.  :func:`reference_decision` runs it with the model zoo's own code
(``WorldActionModel.predict_actions``); :class:`FastPolicyCore` computes the same function with the same
weights through these exact rewrites, each behind a switch of :class:`InferenceOptions`:

* ``dtype``: inference weights in bf16 (the Euler state and the returned actions stay fp32);
* ``sdpa``: ``"fused"`` restricts attention to the flash / memory-efficient / cuDNN kernels (an error
  if a call cannot use them), ``"math"`` forces the unfused kernel; q/k/v are laid out (B, N, h, d) in
  memory so the fused kernels read them without copies, and an all-valid prompt drops its key mask;
* ``cached_interface``: the predictor runs once per decision (``False``: at every Euler step);
* ``cache_prompt``: text projections and their cross-attention K/V once per prompt (:meth:`set_prompt`);
  per decision only the state token's K/V, once for all Euler steps;
* ``precompute_time``: the tau schedule is fixed, so flow-time embeddings and every adaptive-norm
  modulation are computed once at construction, on device (no host work inside the loop);
* ``skip_future_head``: the interface of the last layer is the K/V of its normalized input at the
  context positions, so the last block's attention, cross-attention and MLP, the final norm and the
  future projection are skipped (only the decoded future latents use them);
* ``compile``: ``torch.compile`` of the per-layer functions (one graph shared by all layers) and of the
  encoder's repeated blocks;
* ``cuda_graphs``: the whole fixed-shape decision captured once and replayed (CUDA only), static
  buffers, no host synchronization.  An encoder that copies host tensors to the device per call (found
  by :class:`HostToDeviceProbe` at construction) cannot be captured: its pass then runs eagerly in front
  of the captured predictor + expert, and ``graph_note`` says so.

Compared with the reference, only rounding differs: the tests hold fp32 to 1e-5 and bf16 to 5% of the
action scale.  Inputs are preprocessed pixels (``FrozenEncoder.preprocess``) or context latents.

Shape letters as in ``vjepa_wam/constants.py``; X = B * V (views encoded independently), Nc context
tokens, J layers, G = steps of the Euler schedule.  Per-layer K/V here are laid out (B, N, h, d).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from vjepa_wam.encoders.base import FrozenEncoder
from vjepa_wam.models.action_expert import ActionExpert, ExpertBlock, rms_norm, timestep_embedding
from vjepa_wam.models.layers import CrossAttention
from vjepa_wam.models.predictor import FuturePredictor, PredictorBlock
from vjepa_wam.nn.rope import grid_coords, rope_slice_dim
from vjepa_wam.models.wam import WorldActionModel

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
SDPA_MODES = ("auto", "fused", "math")
KV = tuple[torch.Tensor, torch.Tensor]  # (K_BNhd, V_BNhd)


@dataclass(frozen=True)
class InferenceOptions:
    """Switches of the optimized core; every one keeps the computed function (up to rounding).

    Args:
        dtype: weight / activation dtype, ``"float32"`` or ``"bfloat16"``.
        sdpa: ``"auto"`` (PyTorch's choice), ``"fused"`` (flash / efficient / cuDNN only) or ``"math"``.
        cached_interface: one predictor pass per decision (False reruns it at every Euler step).
        cache_prompt: per-prompt text projections and cross-attention K/V.
        precompute_time: flow-time embeddings and modulations of the fixed schedule computed once.
        skip_future_head: stop the predictor at the last layer's interface.
        compile: ``torch.compile`` the per-layer functions and the encoder blocks.
        cuda_graphs: capture the decision in a CUDA graph (needs a CUDA device).
        graph_encoder: with ``cuda_graphs``, capture the encoder pass too (False: encoder runs eagerly).
        steps: Euler steps (10 in the paper, dt = 1 / steps).
    """

    dtype: str = "float32"
    sdpa: str = "auto"
    cached_interface: bool = True
    cache_prompt: bool = True
    precompute_time: bool = True
    skip_future_head: bool = True
    compile: bool = False
    cuda_graphs: bool = False
    graph_encoder: bool = True
    steps: int = 10

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"InferenceOptions.dtype={self.dtype!r}; expected one of {sorted(DTYPES)}")
        if self.sdpa not in SDPA_MODES:
            raise ValueError(f"InferenceOptions.sdpa={self.sdpa!r}; expected one of {SDPA_MODES}")
        if self.steps < 1:
            raise ValueError(f"InferenceOptions.steps={self.steps}; expected >= 1")

    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]

    def replace(self, **changes: object) -> InferenceOptions:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


def sdpa_backends(mode: str) -> list | None:
    """The SDPA backends a mode allows (None: PyTorch's default choice)."""
    from torch.nn.attention import SDPBackend

    fused = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.CUDNN_ATTENTION]
    return {"auto": None, "fused": fused, "math": [SDPBackend.MATH]}[mode]


# -- the reference path (model-zoo code) ------------------------------------------------------------------
def encode_context_pixels(
    encoder: FrozenEncoder, pixels_XCTHW: torch.Tensor, views: int, context_tubelets: int = 1
) -> torch.Tensor:
    """Context latents (B, Nc, D) from preprocessed pixels (``FrozenEncoder.preprocess`` output).

    The encoder's context call without its preprocessing: future tokens (if any) are dropped right after
    patch embedding; the output is re-ordered (tubelet, view, row, column).
    """
    h, w = encoder.contract.grid
    tokens = encoder.embed(pixels_XCTHW)
    feats = encoder.blocks_forward(tokens[:, : context_tubelets * h * w], range(context_tubelets))
    x = feats.unflatten(0, (-1, views)).unflatten(2, (context_tubelets, h * w))  # (B, V, P, hw, D)
    return x.transpose(1, 2).flatten(1, 3)


@torch.inference_mode()
def reference_decision(
    model: WorldActionModel,
    encoder: FrozenEncoder | None,
    inputs: torch.Tensor,
    text_BLE: torch.Tensor,
    text_mask_BL: torch.Tensor,
    state_BS: torch.Tensor,
    noise_BKA: torch.Tensor,
    steps: int = 10,
    cached: bool = True,
) -> torch.Tensor:
    """One decision with the model zoo's code: ``inputs`` are pixels (X, C, T', R, R) or context latents."""
    context = inputs if encoder is None else encode_context_pixels(encoder, inputs, model.geometry.views)
    return model.predict_actions(context, text_BLE, text_mask_BL, state_BS, steps, noise_BKA, cached)


# -- per-layer functions of the optimized path (compiled once, shared by all layers) -----------------------
def head_rope_tables(coords_N3: torch.Tensor, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cos / sin of the predictor's interleaved 3D RoPE over the whole head dim: (N, 1, d) float32 each.

    The tail channels past the three rotated slices get cos 1, sin 0 (unrotated), as in ``rope.py``.
    """
    s = rope_slice_dim(head_dim)
    omega = 1.0 / 10000 ** (torch.arange(s // 2, device=coords_N3.device, dtype=torch.float32) / (s / 2))
    angles = torch.cat([coords_N3[:, i : i + 1].float() * omega for i in range(3)], dim=-1).repeat_interleave(2, -1)
    tail = head_dim - 3 * s
    cos = F.pad(angles.cos(), (0, tail), value=1.0)
    sin = F.pad(angles.sin(), (0, tail), value=0.0)
    return cos[:, None], sin[:, None]


def rotate_heads(x_BNhd: torch.Tensor, cos_N1d: torch.Tensor, sin_N1d: torch.Tensor) -> torch.Tensor:
    """Interleaved rotation of channel pairs (2i, 2i+1), computed in fp32 like ``rope.apply_rope_3d``."""
    xf = x_BNhd.float()
    x1, x2 = xf.unflatten(-1, (-1, 2)).unbind(-1)
    rotated = torch.stack((-x2, x1), dim=-1).flatten(-2)
    return (xf * cos_N1d + rotated * sin_N1d).to(x_BNhd.dtype)


def attend(q_BNhd: torch.Tensor, k_BNhd: torch.Tensor, v_BNhd: torch.Tensor, mask_B11L=None) -> torch.Tensor:
    """SDPA on (B, N, h, d) layouts (transposed views, no copies) -> (B, N, h*d)."""
    out = F.scaled_dot_product_attention(
        q_BNhd.transpose(1, 2), k_BNhd.transpose(1, 2), v_BNhd.transpose(1, 2), mask_B11L
    )
    return out.transpose(1, 2).flatten(2)


def cross_kv(cross: CrossAttention, cond_BLM: torch.Tensor) -> KV:
    """K / V of a condition sequence for one cross-attention: (B, L, h, d) each."""
    return cross.kv(cond_BLM).unflatten(-1, (2, cross.heads, -1)).unbind(2)


def cross_attend(cross: CrossAttention, h_BNM: torch.Tensor, k_BLhd, v_BLhd, mask_B11L) -> torch.Tensor:
    q = cross.q(h_BNM).unflatten(-1, (cross.heads, -1))
    return cross.proj(attend(q, k_BLhd, v_BLhd, mask_B11L))


def predictor_layer(
    block: PredictorBlock, x_BNM: torch.Tensor, cos_N1d, sin_N1d, cond_k, cond_v, cond_mask
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One predictor block (same maths as ``PredictorBlock.forward``); returns tokens, K (RoPE), V."""
    q, k, v = block.qkv(block.norm1(x_BNM)).unflatten(-1, (3, block.heads, -1)).unbind(2)
    q, k = rotate_heads(q, cos_N1d, sin_N1d), rotate_heads(k, cos_N1d, sin_N1d)
    x_BNM = x_BNM + block.proj(attend(q, k, v))
    x_BNM = x_BNM + cross_attend(block.cross, block.norm2(x_BNM), cond_k, cond_v, cond_mask)
    x_BNM = x_BNM + block.mlp(block.norm3(x_BNM))
    return x_BNM, k, v


def last_interface(block: PredictorBlock, x_ctx_BNM: torch.Tensor, cos_N1d, sin_N1d) -> KV:
    """K (RoPE) and V of the last block at the context positions only: the rest of the block is unused."""
    inner = block.proj.in_features
    bias = None if block.qkv.bias is None else block.qkv.bias[inner:]
    k, v = (
        F.linear(block.norm1(x_ctx_BNM), block.qkv.weight[inner:], bias).unflatten(-1, (2, block.heads, -1)).unbind(2)
    )
    return rotate_heads(k, cos_N1d, sin_N1d), v


def expert_layer(
    block: ExpertBlock, x_BKM: torch.Tensor, mod_B16M, joint_k, joint_v, cond_k, cond_v, cond_mask
) -> torch.Tensor:
    """One expert block (same maths as ``ExpertBlock.forward``) with its modulation given.

    ``joint_k`` / ``joint_v`` (B, Nc + K, h, d) hold the layer's context interface in front; the action
    K / V are written behind it in place (no concatenation per step).
    """
    shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = mod_B16M.chunk(6, dim=-1)
    h = rms_norm(x_BKM) * (1 + scale_a) + shift_a
    q, k, v = block.qkv(h).unflatten(-1, (3, block.heads, -1)).unbind(2)
    n_ctx = joint_k.shape[1] - k.shape[1]
    joint_k[:, n_ctx:] = k
    joint_v[:, n_ctx:] = v
    x_BKM = x_BKM + gate_a * block.proj(attend(q, joint_k, joint_v))
    x_BKM = x_BKM + cross_attend(block.cross, block.cond_norm(x_BKM), cond_k, cond_v, cond_mask)
    h = rms_norm(x_BKM) * (1 + scale_m) + shift_m
    return x_BKM + gate_m * block.mlp(h)


class HostToDeviceProbe(TorchDispatchMode):
    """Records whether any op turns a host (CPU) tensor into a tensor on ``device_type``: such copies
    synchronize with the host and cannot be captured in a CUDA graph."""

    def __init__(self, device_type: str) -> None:
        super().__init__()
        self.device_type, self.found = device_type, False

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # the TorchDispatchMode protocol
        out = func(*args, **(kwargs or {}))
        inputs = [a for a in (*args, *(kwargs or {}).values()) if isinstance(a, torch.Tensor)]
        outputs = out if isinstance(out, (tuple, list)) else (out,)
        if any(t.device.type == "cpu" and t.dim() > 0 for t in inputs) and any(
            isinstance(o, torch.Tensor) and o.device.type == self.device_type for o in outputs
        ):
            self.found = True
        return out


def _token_coords(pred: FuturePredictor) -> torch.Tensor:
    """The predictor's (tubelet, row, column) token coordinates in fp32, rebuilt from its geometry: its
    ``coords_N3`` buffer is rounded when the module is cast to bf16 (``Module.to`` casts float buffers)."""
    g, cfg = pred.geometry, pred.cfg
    tubelets = range(g.context_tubelets + (g.future_tubelets if cfg.future_queries else 0))
    return grid_coords(tubelets, g.views, g.grid, cfg.canonical_grid)


def _in_dtype(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """``module`` itself when already in ``dtype``, else a cast copy (the caller's module stays as it is)."""
    first = next(module.parameters(), None)
    return module if first is None or first.dtype == dtype else copy.deepcopy(module).to(dtype)


def compile_repeated_blocks(module: nn.Module) -> None:
    """``torch.compile`` every block of every ModuleList in ``module``, in place (one graph per block class)."""
    for child in module.modules():
        if isinstance(child, nn.ModuleList):
            for block in child:
                block.compile(dynamic=False)


@dataclass
class _Prompt:
    """Per-prompt state: raw text, key mask (None when all valid) and, when cached, per-layer text K/V."""

    text_BLE: torch.Tensor
    mask_B11L: torch.Tensor | None  # condition mask [text; state], shaped for SDPA
    predictor_kv: list[KV]
    expert_kv: list[KV]

    def tensors(self) -> list[torch.Tensor]:
        kv = [t for pair in self.predictor_kv + self.expert_kv for t in pair]
        return [self.text_BLE] + ([] if self.mask_B11L is None else [self.mask_B11L]) + kv


class FastPolicyCore(nn.Module):
    """The action-prediction core of a :class:`WorldActionModel` (+ optionally its frozen encoder), optimized.

    Usage: ``core.set_prompt(text_BLE, text_mask_BL)`` once per instruction, then
    ``core(inputs, state_BS, noise_BKA)`` per decision, where ``inputs`` are preprocessed pixels
    (X, C, T', R, R) from ``encoder.preprocess`` when an encoder is given, else context latents (B, Nc, D).
    Returns the normalized action chunk (B, K, A) in fp32.

    Args:
        model: the trained model; used as is when already in ``options.dtype``, else a cast copy.
        encoder: the frozen encoder whose context pass is part of the core (None: latents are given); cast
            like the model; with ``options.compile`` its repeated blocks are compiled in place.
        options: the optimization switches.
    """

    def __init__(
        self, model: WorldActionModel, encoder: FrozenEncoder | None = None, options: InferenceOptions | None = None
    ) -> None:
        super().__init__()
        opts = options or InferenceOptions()
        if opts.cuda_graphs and not torch.cuda.is_available():
            raise ValueError("InferenceOptions.cuda_graphs=True needs a CUDA device; none is available")
        self.options, dtype = opts, opts.torch_dtype
        self.model = _in_dtype(model, dtype).eval()
        self.encoder = None if encoder is None else _in_dtype(encoder, dtype).eval()
        pred = self.model.predictor
        cos, sin = head_rope_tables(_token_coords(pred).to(pred.coords_N3.device), pred.cfg.head_dim)
        self.register_buffer("rope_cos_N1d", cos, persistent=False)
        self.register_buffer("rope_sin_N1d", sin, persistent=False)
        if opts.precompute_time:
            with torch.no_grad():
                mods, final = self._time_conditioning(self._tau_schedule())
            self.register_buffer("mods_GJX", mods, persistent=False)
            self.register_buffer("final_mod_GX", final, persistent=False)
        self.graph_note = ""  # why the encoder pass was left out of the CUDA graph, if it was
        if opts.cuda_graphs and opts.graph_encoder and self.encoder is not None and self._encoder_copies_host_data():
            self.options = opts = opts.replace(graph_encoder=False)
            self.graph_note = "the encoder copies host tensors to the device per call: its pass runs outside the graph"
        fns: tuple[Callable, ...] = (predictor_layer, last_interface, expert_layer)
        if opts.compile:
            fns = tuple(torch.compile(f, dynamic=False) for f in fns)
            if self.encoder is not None:
                compile_repeated_blocks(self.encoder)
        self._predictor_layer, self._last_interface, self._expert_layer = fns
        self._prompt: _Prompt | None = None
        self._graph: torch.cuda.CUDAGraph | None = None
        self._graph_key: tuple | None = None
        self._static_in: list[torch.Tensor] = []
        self._static_out: torch.Tensor | None = None
        self.last_future_BND: torch.Tensor | None = None  # decoded futures when skip_future_head=False

    @property
    def device(self) -> torch.device:
        return self.rope_cos_N1d.device

    @torch.inference_mode()
    def _encoder_copies_host_data(self) -> bool:
        """One eager encoder pass on zeros, watched for host-to-device copies (illegal inside a graph capture)."""
        c, g = self.encoder.contract, self.model.geometry
        frames = len(c.frames_per_tubelet) * g.context_tubelets
        pixels = torch.zeros(g.views, 3, frames, c.resolution, c.resolution, device=self.device)
        with HostToDeviceProbe(self.device.type) as probe:
            self._encode(pixels)
        return probe.found

    # -- prompt ----------------------------------------------------------------------------------------
    @torch.inference_mode()
    def set_prompt(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None = None) -> None:
        """Cache an instruction's text embedding (B, L, E); ``text_mask_BL`` True at valid tokens (None: all)."""
        text = text_BLE.to(self.device, self.options.torch_dtype)
        mask = None
        if text_mask_BL is not None and not bool(text_mask_BL.all()):  # once per prompt; an all-valid mask is dropped
            valid = text_mask_BL.to(self.device, torch.bool)
            mask = torch.cat([valid, torch.ones_like(valid[:, :1])], dim=1)[:, None, None]
        pred, exp = self.model.predictor, self.model.expert
        pkv, ekv = [], []
        if self.options.cache_prompt:
            ptext, etext = pred.condition.text(text), exp.condition.text(text)
            pkv = [cross_kv(b.cross, ptext) for b in pred.blocks]
            ekv = [cross_kv(b.cross, etext) for b in exp.blocks]
        self._adopt_prompt(_Prompt(text, mask, pkv, ekv))

    def _adopt_prompt(self, new: _Prompt) -> None:
        """Keep the tensors a captured graph reads (copy in place) when the shapes allow, else re-capture."""
        old = self._prompt
        same = old is not None and [t.shape for t in old.tensors()] == [t.shape for t in new.tensors()]
        if self._graph is not None and same and (old.mask_B11L is None) == (new.mask_B11L is None):
            for dst, src in zip(old.tensors(), new.tensors()):
                dst.copy_(src)
            return
        self._prompt, self._graph = new, None

    # -- pieces of a decision --------------------------------------------------------------------------
    def _tau_schedule(self) -> torch.Tensor:
        dt = 1.0 / self.options.steps
        return torch.tensor([i * dt for i in range(self.options.steps)], dtype=torch.float32, device=self.device)

    def _time_conditioning(self, tau_G: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Modulations (G, J, 6M) of every expert block and the final one (G, 2M) at flow times ``tau_G``."""
        exp = self.model.expert
        time = exp.time_mlp(timestep_embedding(tau_G, exp.cfg.time_embed_dim).to(self.options.torch_dtype))
        silu = F.silu(time)
        return torch.stack([b.modulation(silu) for b in exp.blocks], dim=1), exp.final_modulation(silu)

    def _step_modulation(self, step: int, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(J, B|1, 1, 6M) block modulations and (B|1, 1, 2M) final modulation of Euler step ``step``."""
        if self.options.precompute_time:
            return self.mods_GJX[step][:, None, None], self.final_mod_GX[step][None, None]
        tau = torch.full((batch,), step * (1.0 / self.options.steps), device=self.device, dtype=torch.float32)
        mods, final = self._time_conditioning(tau)
        return mods.transpose(0, 1)[:, :, None], final[:, None]

    def _condition_kv(
        self, module: FuturePredictor | ActionExpert, cached: list[KV], state_BS
    ) -> list[KV] | torch.Tensor:
        """Per-layer cross-attention K/V of [text; state] from the prompt cache, or (cache off) the projected
        condition sequence (B, L + 1, M) whose K/V each layer computes at every call, as the reference does."""
        state_tok = module.condition.state(state_BS)[:, None]
        if self.options.cache_prompt:
            pairs = zip(cached, (cross_kv(b.cross, state_tok) for b in module.blocks))
            return [(torch.cat([tk, sk], 1), torch.cat([tv, sv], 1)) for (tk, tv), (sk, sv) in pairs]
        return torch.cat([module.condition.text(self._prompt.text_BLE), state_tok], dim=1)

    @staticmethod
    def _layer_kv(module: FuturePredictor | ActionExpert, cond: list[KV] | torch.Tensor) -> list[KV]:
        return cond if isinstance(cond, list) else [cross_kv(b.cross, cond) for b in module.blocks]

    def _interface(self, context_BND: torch.Tensor, state_BS: torch.Tensor) -> list[KV]:
        """The predictor pass: per-layer (K with RoPE, V) at the context positions, (B, Nc, h, d) each."""
        pred, prompt = self.model.predictor, self._prompt
        nc, cos, sin = pred.n_context, self.rope_cos_N1d, self.rope_sin_N1d
        cond = self._layer_kv(pred, self._condition_kv(pred, prompt.predictor_kv, state_BS))
        full = len(pred.blocks) - 1 if self.options.skip_future_head else len(pred.blocks)
        x, out = pred.embed_tokens(context_BND), []
        for block, (ck, cv) in zip(pred.blocks[:full], cond):
            x, k, v = self._predictor_layer(block, x, cos, sin, ck, cv, prompt.mask_B11L)
            out.append((k[:, :nc], v[:, :nc]))
        if self.options.skip_future_head:
            out.append(self._last_interface(pred.blocks[-1], x[:, :nc], cos[:nc], sin[:nc]))
        elif pred.cfg.future_queries:
            self.last_future_BND = pred.out_proj(pred.norm(x[:, nc:]))
        return out

    def _velocity(self, x_BKA: torch.Tensor, step: int, joint: list[KV], cond: list[KV] | torch.Tensor):
        """Expert velocity at Euler step ``step`` (``cond`` from :meth:`_condition_kv`)."""
        exp = self.model.expert
        noisy = x_BKA.to(self.options.torch_dtype)
        h = exp.action_in(torch.cat([noisy, torch.ones_like(noisy)], dim=-1)) + exp.pos_embed
        mods, final = self._step_modulation(step, x_BKA.shape[0])
        for block, mod, (jk, jv), (ck, cv) in zip(exp.blocks, mods, joint, self._layer_kv(exp, cond)):
            h = self._expert_layer(block, h, mod, jk, jv, ck, cv, self._prompt.mask_B11L)
        shift, scale = final.chunk(2, dim=-1)
        return exp.out(rms_norm(h) * (1 + scale) + shift)

    def _joint_buffers(self, interface: list[KV], chunk: int) -> list[KV]:
        """Per layer (B, Nc + K, h, d) K/V buffers with the context interface in front."""
        joint = []
        for k, v in interface:
            b, nc, heads, d = k.shape
            jk, jv = k.new_empty(b, nc + chunk, heads, d), v.new_empty(b, nc + chunk, heads, d)
            jk[:, :nc], jv[:, :nc] = k, v
            joint.append((jk, jv))
        return joint

    def _policy(self, context_BND: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor) -> torch.Tensor:
        """Predictor + Euler loop from context latents; the Euler state stays fp32."""
        dtype, steps, chunk = self.options.torch_dtype, self.options.steps, noise_BKA.shape[1]
        context, state = context_BND.to(dtype), state_BS.to(dtype)
        cond = self._condition_kv(self.model.expert, self._prompt.expert_kv, state)
        joint = self._joint_buffers(self._interface(context, state), chunk) if self.options.cached_interface else None
        x = noise_BKA.float()
        for step in range(steps):
            layers = joint or self._joint_buffers(self._interface(context, state), chunk)
            x = x + (1.0 / steps) * self._velocity(x, step, layers, cond).float()
        return x

    def _decide(self, inputs: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor) -> torch.Tensor:
        context = inputs if self.encoder is None else self._encode(inputs)
        return self._policy(context, state_BS, noise_BKA)

    def _encode(self, pixels_XCTHW: torch.Tensor) -> torch.Tensor:
        g = self.model.geometry
        return encode_context_pixels(
            self.encoder, pixels_XCTHW.to(self.options.torch_dtype), g.views, g.context_tubelets
        )

    # -- entry point -----------------------------------------------------------------------------------
    @torch.inference_mode()
    def forward(
        self, inputs: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor | None = None
    ) -> torch.Tensor:
        """One decision: normalized action chunk (B, K, A), fp32."""
        if self._prompt is None:
            raise ValueError("FastPolicyCore: call set_prompt(text_BLE, text_mask_BL) before the first decision")
        exp, b = self.model.expert, state_BS.shape[0]
        if self._prompt.text_BLE.shape[0] != b:
            raise ValueError(f"prompt batch {self._prompt.text_BLE.shape[0]} != state batch {b}; call set_prompt again")
        if noise_BKA is None:
            noise_BKA = torch.randn(b, exp.chunk, exp.action_dim, device=self.device)
        backends = sdpa_backends(self.options.sdpa)
        from torch.nn.attention import sdpa_kernel

        with sdpa_kernel(backends) if backends else contextlib.nullcontext():
            if self.options.cuda_graphs:
                return self._replay(inputs, state_BS, noise_BKA)
            return self._decide(inputs.to(self.device), state_BS.to(self.device), noise_BKA.to(self.device))

    def _replay(self, inputs: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor) -> torch.Tensor:
        """Copy the inputs into the static buffers and replay the captured decision (capture on first use)."""
        whole = self.encoder is None or self.options.graph_encoder
        if not whole:
            inputs = self._encode(inputs.to(self.device))
        args = (inputs, state_BS, noise_BKA)
        key = tuple((t.shape, t.dtype) for t in args)
        if self._graph is None or key != self._graph_key:
            self._capture(self._decide if whole else self._policy, args, key)
        for buf, t in zip(self._static_in, args):
            buf.copy_(t)
        self._graph.replay()
        return self._static_out.clone()

    def _capture(self, fn: Callable, args: tuple[torch.Tensor, ...], key: tuple) -> None:
        static = [t.to(self.device).clone() for t in args]
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up off the capture: compilation, cuBLAS / cuDNN workspaces
            for _ in range(2):
                fn(*static)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = fn(*static)
        self._graph, self._graph_key, self._static_in, self._static_out = graph, key, static, out
