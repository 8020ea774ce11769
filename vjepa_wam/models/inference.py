"""The inference core: one decision of a trained policy, optimized from outside the model (paper Sec. 5.5,
appendix "Action-Prediction Inference Profiling Protocol").

One decision = frozen-encoder context pass + one predictor pass + ``steps`` Euler steps of the action expert.
:class:`FastPolicyCore` runs it with the model's own blocks and methods (``WorldActionModel.prompt_kv``,
``action_context``, ``ActionExpert.velocity``: the code of ``predict_actions`` and of training) and adds only
orchestration, each piece behind a switch of :class:`InferenceOptions`:

* ``dtype``: inference weights in bf16 (the Euler state and the returned actions stay fp32);
* ``sdpa``: ``"fused"`` restricts attention to the flash / memory-efficient / cuDNN kernels (an error if a call
  cannot use them), ``"math"`` forces the unfused kernel; an all-valid prompt drops its key mask;
* ``cached_interface``: the predictor runs once per decision (``False``: at every Euler step);
* ``cache_prompt``: the text K/V of every layer once per prompt (:meth:`FastPolicyCore.set_prompt`); per
  decision only the state token's K/V;
* ``precompute_time``: the tau schedule is fixed, so every adaptive-norm modulation is computed once at
  construction, on device (no host work inside the loop);
* ``skip_future_head``: the last predictor block stops at its interface (``decode_future=False``);
* ``compile``: ``torch.compile`` of every repeated block (one graph per block class) of the model and encoder;
* ``cuda_graphs``: the whole fixed-shape decision captured once and replayed (CUDA only), static buffers, no
  host synchronization.  An encoder that copies host tensors to the device per call (found by
  :class:`HostToDeviceProbe` at construction) cannot be captured: its pass then runs eagerly in front of the
  captured predictor + expert, and ``graph_note`` says so.

Compared with ``predict_actions`` only rounding differs: the tests hold fp32 to 1e-5 and bf16 to 5% of the
action scale.  :meth:`FastPolicyCore.context` and :meth:`FastPolicyCore.velocity` are public, so that a guided
sampler evaluates the same velocity over the same cached context.  Inputs are preprocessed pixels
(``FrozenEncoder.preprocess``) or context latents.

Shape letters as in ``vjepa_wam/core/constants.py``; X = B * V (views encoded independently), G = Euler steps.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from vjepa_wam.encoders.base import FrozenEncoder
from vjepa_wam.models.cache import ActionContext, PromptKV, TimeConditioning
from vjepa_wam.models.flow import euler_sample, flow_time
from vjepa_wam.models.wam import WorldActionModel

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
SDPA_MODES = ("auto", "fused", "math")


@dataclass(frozen=True)
class InferenceOptions:
    """Switches of the inference core; every one keeps the computed function (up to rounding).

    Args:
        dtype: weight / activation dtype, ``"float32"`` or ``"bfloat16"``.
        sdpa: ``"auto"`` (PyTorch's choice), ``"fused"`` (flash / efficient / cuDNN only) or ``"math"``.
        cached_interface: one predictor pass per decision (False reruns it at every Euler step).
        cache_prompt: per-prompt text K/V of every layer.
        precompute_time: modulations of the fixed Euler schedule computed once.
        skip_future_head: stop the predictor at the last layer's interface.
        compile: ``torch.compile`` the repeated blocks of the model and the encoder.
        cuda_graphs: capture the decision in a CUDA graph (needs a CUDA device).
        graph_encoder: with ``cuda_graphs``, capture the encoder pass too (False: encoder runs eagerly).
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

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"InferenceOptions.dtype={self.dtype!r}; expected one of {sorted(DTYPES)}")
        if self.sdpa not in SDPA_MODES:
            raise ValueError(f"InferenceOptions.sdpa={self.sdpa!r}; expected one of {SDPA_MODES}")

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
    """One decision by ``predict_actions``: ``inputs`` are pixels (X, C, T', R, R) or context latents."""
    context = inputs if encoder is None else encode_context_pixels(encoder, inputs, model.geometry.views)
    return model.predict_actions(context, text_BLE, text_mask_BL, state_BS, steps, noise_BKA, cached)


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


def compile_repeated_blocks(module: nn.Module) -> None:
    """``torch.compile`` every block of every ModuleList in ``module``, in place (one graph per block class)."""
    for child in module.modules():
        if isinstance(child, nn.ModuleList):
            for block in child:
                block.compile(dynamic=False)


def _private(module: nn.Module, dtype: torch.dtype, copy_anyway: bool) -> nn.Module:
    """``module`` itself when in ``dtype`` and not to be modified, else a (cast) copy: the caller's stays as it is."""
    first = next(module.parameters(), None)
    if first is None or (first.dtype == dtype and not copy_anyway):
        return module
    return copy.deepcopy(module).to(dtype)


@dataclass
class Prompt:
    """An instruction batch prepared for decisions: its text K/V (``cache_prompt``) or the raw embedding they are
    computed from at every decision."""

    text_BLE: torch.Tensor
    mask_BL: torch.Tensor | None  # None when every token is valid
    kv: PromptKV | None

    @staticmethod
    def stack(prompts: Sequence[Prompt]) -> Prompt:
        """One batch of several prompts (e.g. one row each), zero-padded to the longest; padding is masked."""
        if len(prompts) == 1:
            return prompts[0]
        length = max(p.text_BLE.shape[1] for p in prompts)
        text = torch.cat([F.pad(p.text_BLE, (0, 0, 0, length - p.text_BLE.shape[1])) for p in prompts])
        mask = None
        if any(p.mask_BL is not None or p.text_BLE.shape[1] < length for p in prompts):
            valid = [torch.ones(p.text_BLE.shape[:2], dtype=torch.bool, device=text.device) if p.mask_BL is None
                     else p.mask_BL for p in prompts]
            mask = torch.cat([F.pad(m, (0, length - m.shape[1])) for m in valid])
        kv = None if prompts[0].kv is None else PromptKV.stack([p.kv for p in prompts])
        return Prompt(text, mask, kv)

    def tensors(self) -> list[torch.Tensor]:
        own = [self.text_BLE] + ([] if self.mask_BL is None else [self.mask_BL])
        return own + ([] if self.kv is None else self.kv.tensors())


class FastPolicyCore(nn.Module):
    """The action-prediction core of a :class:`WorldActionModel` (+ optionally its frozen encoder), optimized.

    Usage: ``core.set_prompt(text_BLE, text_mask_BL)`` once per instruction (or :meth:`prompt` per batch of
    instructions, passed to each call), then ``core(inputs, state_BS, noise_BKA)`` per decision, where
    ``inputs`` are preprocessed pixels (X, C, T', R, R) from ``encoder.preprocess`` when an encoder is given,
    else context latents (B, Nc, D).  Returns the normalized action chunk (B, K, A) in fp32.

    Args:
        model: the trained model; used as is when already in ``options.dtype`` (and not compiled), else a copy.
        encoder: the frozen encoder whose context pass is part of the core (None: latents are given); cast like
            the model; with ``options.compile`` its repeated blocks are compiled in place.
        options: the optimization switches.
        euler_steps: Euler steps of the sampler (the model config's ``euler_steps``, dt = 1 / euler_steps).
    """

    def __init__(
        self, model: WorldActionModel, encoder: FrozenEncoder | None = None, options: InferenceOptions | None = None,
        *, euler_steps: int,
    ) -> None:
        super().__init__()
        opts = options or InferenceOptions()
        if not (isinstance(euler_steps, int) and euler_steps >= 1):
            raise ValueError(f"FastPolicyCore euler_steps={euler_steps!r}; expected an integer >= 1")
        self.euler_steps = euler_steps
        if opts.cuda_graphs and not torch.cuda.is_available():
            raise ValueError("InferenceOptions.cuda_graphs=True needs a CUDA device; none is available")
        self.options, dtype = opts, opts.torch_dtype
        self.model = _private(model, dtype, copy_anyway=opts.compile).eval()
        self.encoder = None if encoder is None else _private(encoder, dtype, copy_anyway=False).eval()
        if opts.precompute_time:
            with torch.no_grad():
                both = self.model.expert.time_conditioning(self._tau_schedule())
            self.register_buffer("block_mods_JG1X", torch.stack(list(both.blocks)), persistent=False)
            self.register_buffer("final_mods_G1X", both.final, persistent=False)
        self.graph_note = ""  # why the encoder pass was left out of the CUDA graph, if it was
        if opts.cuda_graphs and opts.graph_encoder and self.encoder is not None and self._encoder_copies_host_data():
            self.options = opts = opts.replace(graph_encoder=False)
            self.graph_note = "the encoder copies host tensors to the device per call: its pass runs outside the graph"
        if opts.compile:
            compile_repeated_blocks(self.model)
            if self.encoder is not None:
                compile_repeated_blocks(self.encoder)
        self._prompt: Prompt | None = None
        self._graph: torch.cuda.CUDAGraph | None = None
        self._graph_key: tuple | None = None
        self._static_in: list[torch.Tensor] = []
        self._static_out: torch.Tensor | None = None
        self.last_future_BND: torch.Tensor | None = None  # decoded futures of the last decision (head not skipped)

    @property
    def device(self) -> torch.device:
        return self.model.expert.pos_embed.device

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
    @torch.no_grad()
    def prompt(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None = None) -> Prompt:
        """An instruction batch's text embedding (B, L, E) prepared for decisions (its K/V with ``cache_prompt``);
        ``text_mask_BL`` True at valid tokens (None: all valid; an all-valid mask is dropped)."""
        text = text_BLE.to(self.device, self.options.torch_dtype)
        mask = None
        if text_mask_BL is not None and not bool(text_mask_BL.all()):  # once per prompt
            mask = text_mask_BL.to(self.device, torch.bool)
        kv = self.model.prompt_kv(text, mask) if self.options.cache_prompt else None
        return Prompt(text, mask, kv)

    def set_prompt(self, text_BLE: torch.Tensor, text_mask_BL: torch.Tensor | None = None) -> None:
        """Make an instruction batch the current prompt (see :meth:`prompt`)."""
        self._adopt_prompt(self.prompt(text_BLE, text_mask_BL))

    def _adopt_prompt(self, new: Prompt) -> None:
        """Keep the tensors a captured graph reads (copy in place) when the shapes allow, else re-capture."""
        old = self._prompt
        same = old is not None and [t.shape for t in old.tensors()] == [t.shape for t in new.tensors()]
        if self._graph is not None and same and (old.mask_BL is None) == (new.mask_BL is None):
            for dst, src in zip(old.tensors(), new.tensors()):
                dst.copy_(src)
            return
        self._prompt, self._graph = new, None

    # -- the two public pieces of a decision -------------------------------------------------------------
    def _tau_schedule(self) -> torch.Tensor:
        dt = 1.0 / self.euler_steps  # the values of flow_time, in one tensor
        return torch.tensor([i * dt for i in range(self.euler_steps)], dtype=torch.float32, device=self.device)

    def time(self, step: int) -> TimeConditioning:
        """The expert's modulations at Euler step ``step`` (tau = step / steps)."""
        if self.options.precompute_time:
            return TimeConditioning(self.block_mods_JG1X[:, step : step + 1], self.final_mods_G1X[step : step + 1])
        return self.model.expert.time_conditioning(flow_time(step, self.euler_steps, 1, self.device))

    @torch.no_grad()
    def context(self, inputs: torch.Tensor, state_BS: torch.Tensor, prompt: Prompt | None = None) -> ActionContext:
        """Imagine: the encoder pass (when ``inputs`` are pixels) and the predictor pass of one decision, cached for
        its Euler steps (``prompt`` None: the one of :meth:`set_prompt`)."""
        latents = inputs if self.encoder is None else self._encode(inputs)
        return self._context(latents, state_BS, self._current(prompt, state_BS.shape[0]))

    def velocity(self, x_BKA: torch.Tensor, step: int, ctx: ActionContext) -> torch.Tensor:
        """Act: the expert's velocity (B, K, A), fp32, at Euler step ``step`` over a cached context
        (``ActionExpert.velocity``: the function ``predict_actions`` integrates; differentiable in ``x_BKA``)."""
        return self.model.expert.velocity(x_BKA.to(self.options.torch_dtype), self.time(step), ctx).float()

    def velocity_fn(self, ctx: ActionContext) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``v(a_tau_BKA, tau_B)`` over a cached context at any flow times (a guided sampler's own schedule): the
        same expert velocity as :meth:`velocity`, its modulations computed from ``tau_B``."""
        expert, dtype = self.model.expert, self.options.torch_dtype
        return lambda x, tau_B: expert.velocity(x.to(dtype), expert.time_conditioning(tau_B), ctx).float()

    def _current(self, prompt: Prompt | None, batch: int) -> Prompt:
        prompt = prompt or self._prompt
        if prompt is None:
            raise ValueError("FastPolicyCore: call set_prompt(text_BLE, text_mask_BL) before the first decision")
        if prompt.text_BLE.shape[0] != batch:
            raise ValueError(f"prompt batch {prompt.text_BLE.shape[0]} != state batch {batch}; call set_prompt again")
        return prompt

    def _context(self, latents_BND: torch.Tensor, state_BS: torch.Tensor, prompt: Prompt) -> ActionContext:
        dtype = self.options.torch_dtype
        kv = prompt.kv if prompt.kv is not None else self.model.prompt_kv(prompt.text_BLE, prompt.mask_BL)
        decode_future = not self.options.skip_future_head
        ctx = self.model.action_context(latents_BND.to(dtype), state_BS.to(dtype), kv, decode_future)
        self.last_future_BND = ctx.future_BND
        return ctx

    def _decide(self, latents_BND: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor,
                prompt: Prompt | None = None) -> torch.Tensor:
        """Predictor + Euler loop from context latents; the Euler state stays fp32."""
        prompt = self._current(prompt, state_BS.shape[0])
        cached = self._context(latents_BND, state_BS, prompt) if self.options.cached_interface else None

        def velocity(x_BKA: torch.Tensor, step: int) -> torch.Tensor:
            return self.velocity(x_BKA, step, cached or self._context(latents_BND, state_BS, prompt))

        return euler_sample(velocity, noise_BKA.float(), self.euler_steps)

    def _latents(self, inputs: torch.Tensor) -> torch.Tensor:
        return inputs if self.encoder is None else self._encode(inputs)

    def _encode(self, pixels_XCTHW: torch.Tensor) -> torch.Tensor:
        g = self.model.geometry
        return encode_context_pixels(
            self.encoder, pixels_XCTHW.to(self.options.torch_dtype), g.views, g.context_tubelets
        )

    # -- entry point -----------------------------------------------------------------------------------
    @torch.inference_mode()
    def forward(
        self,
        inputs: torch.Tensor,
        state_BS: torch.Tensor,
        noise_BKA: torch.Tensor | None = None,
        prompt: Prompt | None = None,
    ) -> torch.Tensor:
        """One decision: normalized action chunk (B, K, A), fp32 (``prompt`` None: the one of :meth:`set_prompt`)."""
        exp, b = self.model.expert, state_BS.shape[0]
        if self.options.cuda_graphs and prompt is not None:
            self._adopt_prompt(prompt)  # a captured graph reads the current prompt's tensors
            prompt = None
        self._current(prompt, b)
        if noise_BKA is None:
            noise_BKA = torch.randn(b, exp.chunk, exp.action_dim, device=self.device)
        backends = sdpa_backends(self.options.sdpa)
        from torch.nn.attention import sdpa_kernel

        with sdpa_kernel(backends) if backends else contextlib.nullcontext():
            if self.options.cuda_graphs:
                return self._replay(inputs, state_BS, noise_BKA)
            inputs, state_BS, noise_BKA = (t.to(self.device) for t in (inputs, state_BS, noise_BKA))
            return self._decide(self._latents(inputs), state_BS, noise_BKA, prompt)

    def _replay(self, inputs: torch.Tensor, state_BS: torch.Tensor, noise_BKA: torch.Tensor) -> torch.Tensor:
        """Copy the inputs into the static buffers and replay the captured decision (capture on first use)."""
        whole = self.encoder is None or self.options.graph_encoder
        if not whole:
            inputs = self._encode(inputs.to(self.device))
        args = (inputs, state_BS, noise_BKA)
        key = tuple((t.shape, t.dtype) for t in args)
        if self._graph is None or key != self._graph_key:
            fn: Callable = (lambda x, s, n: self._decide(self._latents(x), s, n)) if whole else self._decide
            self._capture(fn, args, key)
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
