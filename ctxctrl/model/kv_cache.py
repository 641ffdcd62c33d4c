"""The contextual controller's attention memory: the fixed-shape KV cache and its attention kernels.

:class:`KVCache` keeps the keys and values of the latest samples of every layer in ring buffers, with the ALiBi
bias from each slot's age, so that one control step has the same tensor shapes at every sample (compilable,
exportable); :func:`cached_attention` and its hand-written backward (:class:`_CachedAttention`) let training
back-propagate through the buffers without copying them. :func:`compiled_kernels` fuses the two kernels with
inductor. :mod:`ctxctrl.model.transformer` builds the Transformer on top of this module.
"""

from __future__ import annotations

import functools
import sys
from typing import Callable, NamedTuple

import torch

from ..core.validation import check_int

__all__ = [
    "alibi_slopes",
    "KVCache",
    "cached_attention",
    "cached_attention_backward",
    "AttentionKernels",
    "EAGER_KERNELS",
    "compiled_kernels",
    "fallback_notice",
    "KERNEL_RECOMPILE_LIMIT",
]


def alibi_slopes(n_head: int) -> torch.Tensor:
    """Geometric ALiBi slopes ``2^(-8 i / n_head)``, i = 1..n_head (Press et al. 2022)."""
    return torch.tensor([2.0 ** (-8.0 * (i + 1) / n_head) for i in range(n_head)])


class KVCache:
    """Fixed-shape key/value buffers of every layer for incremental (one sample at a time) inference.

    ``slots`` ring-buffer slots per layer hold the keys and values of the latest samples: sample ``t``
    goes to slot ``t % slots``. Every step has the same tensor shapes whatever ``t``, and the ALiBi bias is
    computed from each slot's age, so a step can be compiled once. A slot is visible to the current query
    when it has been written and is younger than ``n_ctx`` samples (the sliding attention window).

    Deployment uses ``slots = n_ctx`` (the ring wraps, memory is constant). Training back-propagates
    through the buffers without copying them (see :class:`_CachedAttention`), which needs every sample of
    the episode kept until the backward pass: ``slots >= episode length``.
    """

    def __init__(
        self,
        keys: torch.Tensor,
        values: torch.Tensor,
        n_ctx: int,
        slopes: torch.Tensor,
        fixed_shape: bool = False,
        functional: bool = False,
    ):
        """A cache over existing buffers ``keys, values (L, B, H, S, hd)``, before its next sample (see
        :meth:`empty` for a new one); ``slopes (H,)`` are the heads' ALiBi slopes."""
        slots = keys.shape[3]
        if slots < n_ctx:
            raise ValueError(f"a KV cache needs at least n_ctx = {n_ctx} slots; got {slots}")
        self.keys, self.values = keys, values  # (L, B, H, S, hd)
        self.key_grads = self.value_grads = None  # (L, B, H, S, hd), filled by the backward pass
        self.backward_t = [None] * keys.shape[0]  # per layer, the sample whose backward ran last
        self.slots, self.n_ctx, self.scale = slots, n_ctx, keys.shape[-1] ** -0.5
        self.t = -1  # the sample being processed
        self.wrapped = False
        self.slot_index = torch.arange(slots, device=keys.device)  # (S,)
        self.slopes = slopes[:, None]  # (H, 1)
        self.slot = self.bias = None
        self.fixed_shape = fixed_shape  # attend over all slots every sample (same shapes: compilable)
        self.functional = functional  # write out of place (DeployableStep: exporters see a pure graph)
        self.kernels = EAGER_KERNELS  # the attention kernels (ContextualControllerModel.start may fuse them)

    @classmethod
    def empty(
        cls,
        n_layer: int,
        batch: int,
        n_head: int,
        head_dim: int,
        slots: int,
        n_ctx: int,
        slopes: torch.Tensor,
        fixed_shape: bool = False,
    ) -> "KVCache":
        """Zero buffers of ``slots`` samples per layer, before the first sample."""
        check_int("slots", slots)
        keys = torch.zeros((n_layer, batch, n_head, slots, head_dim), dtype=slopes.dtype, device=slopes.device)
        return cls(keys, torch.zeros_like(keys), n_ctx, slopes, fixed_shape)

    def advance(self, t: torch.Tensor | None = None) -> None:
        """Move to the next sample (or to sample ``t``, a 0-d int64 tensor, inside an exported graph): its
        slot ``(1,)``, the window of slots the attention reads and their ALiBi bias ``(H, W)`` from their ages."""
        self.t = self.t + 1 if t is None else t
        self.wrapped = bool(self.t >= self.slots) if t is None else False  # reused slots: no backward any more
        # the slots the eager attention reads: until the ring wraps, the visible ones are the contiguous
        # last n_ctx samples (training keeps a slot per sample: a 400-s episode reads 100 slots, not 400)
        if self.fixed_shape or self.wrapped:
            self.window = slice(0, self.slots)
        else:
            self.window = slice(max(0, self.t + 1 - self.n_ctx), self.t + 1)
        index = self.slot_index[self.window]  # (W,)
        age = (self.t + self.slots - index) % self.slots  # (W,) samples since written (operands >= 0:
        # exporters' integer modulo may follow the sign of the dividend)
        visible = (age <= self.t) & (age < self.n_ctx)
        self.bias = torch.where(visible, -self.slopes * age, float("-inf"))  # (H, W)
        self.slot = torch.as_tensor(self.t % self.slots, device=self.slot_index.device).reshape(1)  # (1,)

    def attend(self, layer: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Store this sample's ``k, v (B, H, hd)`` in ``layer``'s slot, attend with ``q (B, H, hd)`` ->
        ``(B, H, hd)``."""
        if torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad):
            return _CachedAttention.apply(q, k, v, self, layer)
        if self.functional:  # a functional write: exporters see a pure graph (no in-place write into a view)
            at = torch.full((1,), layer, dtype=torch.long, device=self.keys.device)
            self.keys = self.keys.index_copy(0, at, self.keys[layer].index_copy(2, self.slot, k[:, :, None])[None])
            self.values = self.values.index_copy(
                0, at, self.values[layer].index_copy(2, self.slot, v[:, :, None])[None]
            )
        else:
            self.write(layer, k, v)
        w = self.window
        return self.kernels.forward(q, self.keys[layer, :, :, w], self.values[layer, :, :, w], self.bias, self.scale)[0]

    def write(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> None:
        """``k, v (B, H, hd)`` into ``layer``'s slot of this sample, in place."""
        self.keys[layer].index_copy_(2, self.slot, k[:, :, None])
        self.values[layer].index_copy_(2, self.slot, v[:, :, None])


def cached_attention(q, keys, values, bias, scale):
    """One query ``q (B, H, hd)`` against the cached ``keys, values (B, H, W, hd)`` with ALiBi ``bias (H, W)``.

    ``W`` is the number of slots read (the window of the last ``n_ctx`` samples until the ring wraps, all
    ``S`` slots after); ``bias`` is ``-inf`` where a slot is not visible. Returns the output ``(B, H, hd)``
    and the attention weights ``(B, H, W)``.
    """
    # one query against W slots of hd = C / H numbers: broadcast products beat batched matmuls on CPU
    scores = (keys * q[:, :, None]).sum(-1) * scale + bias  # (B, H, W)
    p = scores.softmax(-1)
    return (p[..., None] * values).sum(2), p


class _CachedAttention(torch.autograd.Function):
    """:func:`cached_attention` with a hand-written backward that accumulates into gradient buffers.

    Autograd cannot see through in-place writes into a shared buffer, and copying the buffer every sample
    (out of place) costs O(S) memory traffic per step. Instead the backward of sample ``t`` adds its
    contributions to the gradients of all cached keys and values into ``cache.key_grads/value_grads``
    and returns the (by then complete) gradient of sample ``t``'s own key and value: every later sample
    depends on sample ``t`` through the closed loop, so autograd runs their backwards first.
    """

    @staticmethod
    def forward(ctx, q, k, v, cache: KVCache, layer: int):
        w = cache.window
        cache.write(layer, k, v)
        y, p = cache.kernels.forward(
            q, cache.keys[layer, :, :, w], cache.values[layer, :, :, w], cache.bias, cache.scale
        )
        ctx.save_for_backward(q, p)
        ctx.cache, ctx.layer, ctx.slot, ctx.t, ctx.window = cache, layer, cache.slot, cache.t, w
        return y

    @staticmethod
    def backward(ctx, dy):  # dy (B, H, hd)
        q, p = ctx.saved_tensors
        cache, layer, slot = ctx.cache, ctx.layer, ctx.slot
        if cache.wrapped:
            raise RuntimeError(
                f"the KV cache of {cache.slots} slots wrapped around, overwriting samples this "
                "backward pass needs: start the state with slots >= the episode length"
            )
        if cache.key_grads is None:
            cache.key_grads, cache.value_grads = torch.zeros_like(cache.keys), torch.zeros_like(cache.values)
        w = ctx.window
        keys, values = cache.keys[layer, :, :, w], cache.values[layer, :, :, w]  # (B, H, W, hd)
        key_grads, value_grads = cache.key_grads[layer, :, :, w], cache.value_grads[layer, :, :, w]
        last = cache.backward_t[layer]
        if last is not None and ctx.t >= last:  # samples come in decreasing order: a new backward pass
            cache.key_grads[layer].zero_()
            cache.value_grads[layer].zero_()
        cache.backward_t[layer] = ctx.t
        dq = cache.kernels.backward(q, p, dy, keys, values, key_grads, value_grads, cache.scale)
        own = (
            cache.key_grads[layer].index_select(2, slot)[:, :, 0],  # this sample's complete gradients
            cache.value_grads[layer].index_select(2, slot)[:, :, 0],
        )
        return dq, *own, None, None


def cached_attention_backward(q, p, dy, keys, values, key_grads, value_grads, scale):
    """Backward of :func:`cached_attention` for output gradient ``dy (B, H, hd)``: adds into ``key_grads``
    and ``value_grads (B, H, W, hd)`` in place and returns ``dq (B, H, hd)``."""
    value_grads.add_(p[..., None] * dy[:, :, None])  # dL/dV_j += p_j dy
    dp = (values * dy[:, :, None]).sum(-1)  # (B, H, W)
    ds = p * (dp - (p * dp).sum(-1, keepdim=True)) * scale  # softmax backward, with the 1/sqrt(hd)
    key_grads.add_(ds[..., None] * q[:, :, None])
    return (ds[..., None] * keys).sum(2)


class AttentionKernels(NamedTuple):
    """The attention kernels a :class:`KVCache` calls: :func:`cached_attention` and its backward, or the
    same functions compiled (:func:`compiled_kernels`)."""

    forward: Callable
    backward: Callable


EAGER_KERNELS = AttentionKernels(cached_attention, cached_attention_backward)


def fallback_notice(what: str, exc: Exception) -> None:
    """The one line on stderr when a compiled path is unavailable and eager runs instead."""
    print(f"ctxctrl: {what} unavailable ({type(exc).__name__}: {str(exc)[:120]}); using eager", file=sys.stderr)


#: graphs dynamo may compile per attention kernel before it runs new patterns eager (its default: 8)
KERNEL_RECOMPILE_LIMIT = 64


@functools.lru_cache(maxsize=None)
def compiled_kernels() -> AttentionKernels | None:
    """The attention kernels fused by inductor (they read each cached key and value once per pass), compiled
    once per process for any window width (dynamic shapes; inductor caches the code on disk); None, with
    one line on stderr, where compiling fails (no C++ compiler, an unsupported platform)."""
    # Dynamic shapes still compile one graph per pattern of the window (batch or width 1, all slots or a
    # slice of them, another slot count): a process that trains several stages and then serves several
    # batch sizes needs more than dynamo's default of 8 per function, past which it runs them eager.
    try:
        import torch._dynamo

        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, KERNEL_RECOMPILE_LIMIT)
        fwd = torch.compile(cached_attention, dynamic=True)
        bwd = torch.compile(cached_attention_backward, dynamic=True)
        b, h, w, hd = 2, 2, 3, 4  # compile now, not in the middle of a rollout
        q, keys = torch.randn(b, h, hd), torch.randn(b, h, w, hd)
        _, p = fwd(q, keys, keys.clone(), torch.zeros(h, w), 0.5)
        bwd(q, p, q.clone(), keys, keys.clone(), torch.zeros_like(keys), torch.zeros_like(keys), 0.5)
    except Exception as exc:  # eager is always correct
        fallback_notice("compiled attention", exc)
        return None
    return AttentionKernels(fwd, bwd)
