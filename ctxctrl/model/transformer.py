"""The contextual controller: a GPT-like decoder-only Transformer followed by a learned PID output layer.

Read bottom-up, as nanoGPT: attention -> MLP -> block -> config -> Transformer -> PID layer -> controller.

At sample ``k`` the controller reads the token ``(e_k, u_{k-1})`` (tracking error ``e_k = r_k - y_k`` and
previous input of the plant class, normalised with fixed constants of :class:`ControllerConfig` taken from the
class), the Transformer turns the token history into an output sequence ``o_k`` (one channel per input), and
the PID layer gives

    u_k = u_{-1} + u_scale * (Kp (o_k - c) + Ki sum_{j<=k} m_j e_j / e_scale + Kd (o_k - o_{k-1}))

with one learned gain of each kind per input channel; the integral acts on the error itself, so the loop is offset-free
by construction (``m_j = 1``, or, with ``ki_schedule`` R > 1, a factor in ``[1/R, R]`` that the Transformer sets per
sample from one more output channel: gain scheduling of the integral action), and the proportional term is measured
from ``c``, the Transformer's output at rest at the starting input, so a loop switched on at rest stays at rest:
*bumpless* (see :class:`PIDLayer`). The Transformer's head is initialised at zero and its output carries a skip
connection of the normalised error, so the untrained controller *is* the PI of the initial gains (a sane starting loop
for closed-loop training) and training learns the correction.

Positions are encoded by ALiBi (a per-head attention penalty linear in the distance between samples) over a
window of the last ``n_ctx`` samples. Past ``n_ctx`` samples the window slides: the controller keeps
working indefinitely, each layer attending to its most recent ``n_ctx`` positions (so the output depends on
at most the last ``n_layer * (n_ctx - 1) + 1`` tokens), exactly as a full recompute with the same window. Two
computation paths give the same numbers:
:meth:`ContextualTransformer.forward` over a whole sequence (teacher forcing, tests) and
:meth:`ContextualTransformer.step` with the fixed-shape :class:`KVCache` (closed-loop rollouts, deployment,
compiled and exported steps).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import plants as _plants
from .kv_cache import EAGER_KERNELS, AttentionKernels, KVCache, alibi_slopes
from ..core.validation import MAX_MODEL_PARAMETERS, MAX_SIZE, check_int, check_number, from_plain_dict

__all__ = [
    "ControllerConfig",
    "ContextualTransformer",
    "PIDLayer",
    "ContextualControllerModel",
    "DeployableStep",
    "PID_STATE",
    "add_gain_schedule",
    "add_observed",
    "OBSERVABLE",
]


OBSERVABLE = ("y",)  #: the signals a token may carry beside the error and the inputs (ControllerConfig.observe)
MAX_KI_SCHEDULE = 10.0  #: widest range of a scheduled integral gain (the factor within [1/10, 10])


class CausalSelfAttention(nn.Module):
    """Multi-head causal self-attention with ALiBi bias over a sliding window of ``n_ctx`` samples."""

    def __init__(self, config: "ControllerConfig"):
        super().__init__()
        self.n_head, self.n_ctx = config.n_head, config.n_ctx
        self.c_attn = nn.Linear(config.n_embd, 3 * config.n_embd)  # q, k, v in one matmul
        self.c_proj = nn.Linear(config.n_embd, config.n_embd)
        self.register_buffer("slopes", alibi_slopes(config.n_head), persistent=False)  # (H,)

    def _split(self, x: torch.Tensor):
        b, t, c = x.shape
        q, k, v = self.c_attn(x).split(c, dim=2)
        hd = c // self.n_head
        return (z.view(b, t, self.n_head, hd).transpose(1, 2) for z in (q, k, v))  # 3 x (B, H, T, hd)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Whole sequence ``x (B, T, C) -> (B, T, C)``."""
        b, t, c = x.shape
        q, k, v = self._split(x)
        i = torch.arange(t, device=x.device)
        dist = (i[:, None] - i[None, :]).to(x.dtype)  # (T, T) query minus key position
        bias = -self.slopes[:, None, None] * dist  # (H, T, T)
        visible = (dist >= 0) & (dist < self.n_ctx)
        bias = bias.masked_fill(~visible, float("-inf"))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, H, T, hd)
        return self.c_proj(y.transpose(1, 2).reshape(b, t, c))

    def step(self, x: torch.Tensor, cache: "KVCache", layer: int) -> torch.Tensor:
        """One new sample ``x (B, C) -> (B, C)``; writes its key and value into ``cache`` (slot of this sample)."""
        b, c = x.shape
        q, k, v = self.c_attn(x).view(b, 3, self.n_head, c // self.n_head).unbind(1)  # 3 x (B, H, hd)
        return self.c_proj(cache.attend(layer, q, k, v).reshape(b, c))


class MLP(nn.Module):
    """Position-wise feed-forward network ``C -> d_mlp -> C`` with GELU."""

    def __init__(self, config: "ControllerConfig"):
        super().__init__()
        self.c_fc = nn.Linear(config.n_embd, config.d_mlp)
        self.c_proj = nn.Linear(config.d_mlp, config.n_embd)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.c_proj(F.gelu(self.c_fc(x)))


class Block(nn.Module):
    """Pre-norm Transformer block: ``x + attn(ln(x))`` then ``x + mlp(ln(x))``."""

    def __init__(self, config: "ControllerConfig"):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.n_embd)
        self.attn = CausalSelfAttention(config)
        self.ln_2 = nn.LayerNorm(config.n_embd)
        self.mlp = MLP(config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))

    def step(self, x: torch.Tensor, cache: "KVCache", layer: int) -> torch.Tensor:
        """One sample ``x (B, C) -> (B, C)`` against the cached keys and values of earlier samples."""
        x = x + self.attn.step(self.ln_1(x), cache, layer)
        return x + self.mlp(self.ln_2(x))


@dataclass
class ControllerConfig:
    """Architecture and fixed normalisation of the contextual controller (defaults: the paper's Table 2).

    The normalisation and the initial PI default to the plant class's
    (:class:`~ctxctrl.plants.ControllerDefaults`); every per-input tuple has one entry per input of the class.
    ``plant`` is required (keyword): a :class:`~ctxctrl.plants.PlantClass` or its name, kept as the name; only
    :meth:`from_dict` / :meth:`from_checked_dict` fill in ``plants.DEFAULT``, for the files written before it existed.
    """

    n_layer: int = 8  #: Transformer blocks (paper: 8)
    n_head: int = 4  #: attention heads per block (paper: 4)
    n_embd: int = 32  #: width of the residual stream (paper: 32)
    d_mlp: int = 128  #: hidden width of each MLP (paper: 128)
    n_ctx: int = 100  #: attention window in samples (paper: context 100 = one episode)
    plant: str = field(kw_only=True)  #: the plant class it controls (its name): its signals size the token and head
    e_scale: float | None = None  #: tracking error [output unit] that maps to 1.0 in the token and the PID skip
    u_nominal: tuple | None = None  #: input that maps to 0 in the token (default: the class's nominal rest)
    u_scale: tuple | None = None  #: input change per unit of the PID layer's output, per input
    kp_init: tuple | None = None  #: initial proportional gain per input (normalised units)
    ki_init: tuple | None = None  #: initial integral gain per input and sample (normalised units)
    kd_init: tuple | None = None  #: initial derivative gain per input (default the class's, else 0)
    bumpless: bool = True  #: proportional term from the output at rest, o_k - o_rest(u_{-1}): switched on
    #: at rest, the loop stays at rest (False: o_k itself, the controllers of checkpoint version 2, which moved
    #: the plant at switch-on with zero error)
    observe: tuple = ()  #: measured signals the token carries beside (e, u_{k-1}), each as (value - nominal) / scale:
    #: "y", the measured output: where on a nonlinear class's operating curve the loop is (the error alone is
    #: translation-invariant in y). (): the paper's token
    obs_nominal: tuple | None = None  #: value of each observed signal that maps to 0 (default: the class's x0)
    obs_scale: tuple | None = None  #: change of each observed signal that maps to 1 (default: e_scale for "y")
    ki_schedule: float = 1.0  #: range R of the scheduled integral gain: one more head channel g_k scales each
    #: sample's integral increment by R**tanh(g_k) in [1/R, R] (high for a sustained error after a feed step,
    #: low for noise; both inputs alike, so they still integrate one error). 1: fixed learned gains

    def __post_init__(self):
        for f in ("n_layer", "n_head", "n_embd", "d_mlp", "n_ctx"):
            check_int(f"model.{f}", getattr(self, f), 1, MAX_SIZE[f"model.{f}"])
        if self.n_embd % self.n_head:
            raise ValueError(f"model.n_embd ({self.n_embd}) must be a multiple of model.n_head ({self.n_head})")
        if not isinstance(self.bumpless, bool):
            raise ValueError(f"model.bumpless must be true or false; got {self.bumpless!r}")
        self.ki_schedule = check_number(
            "model.ki_schedule (range of the scheduled integral gain; 1: fixed)", self.ki_schedule, 1.0, MAX_KI_SCHEDULE
        )
        if not isinstance(self.plant, (str, _plants.PlantClass)):  # never None: no class is meant by default
            raise ValueError(
                f"model.plant must be the plant class (a PlantClass or one of {', '.join(_plants.names())}); "
                f"got {str(self.plant)[:100]!r}"
            )
        cls = _plants.get(self.plant)  # justified: a model config names its class (the checkpoint format's text)
        if isinstance(self.plant, _plants.PlantClass):
            self.plant = cls.name  # the config is plain data (a checkpoint's JSON): the class by its name
        defaults = cls.controller
        if self.e_scale is None:
            self.e_scale = defaults.e_scale
        if not (isinstance(self.e_scale, (int, float)) and not isinstance(self.e_scale, bool) and self.e_scale > 0):
            raise ValueError(f"model.e_scale must be > 0 {cls.output.unit}; got {self.e_scale!r}")
        self.e_scale = float(self.e_scale)
        fill = {
            "u_nominal": tuple(cls.u0),
            "u_scale": defaults.u_scale,
            "kp_init": defaults.kp_init,
            "ki_init": defaults.ki_init,
            "kd_init": defaults.kd_init or (0.0,) * cls.n_inputs,
        }
        for f, default in fill.items():
            v = tuple(float(x) for x in (default if getattr(self, f) is None else getattr(self, f)))
            if len(v) != cls.n_inputs or not all(math.isfinite(x) for x in v):
                raise ValueError(
                    f"model.{f} must be {cls.n_inputs} finite numbers ({', '.join(cls.input_names)}); "
                    f"got {getattr(self, f)!r}"
                )
            setattr(self, f, v)
        if min(self.u_scale) <= 0:
            raise ValueError(f"model.u_scale must be positive; got {self.u_scale}")
        self._check_observe(cls)

    def _check_observe(self, cls) -> None:
        """Check ``observe`` against the class and fill ``obs_nominal`` / ``obs_scale`` from it."""
        if isinstance(self.observe, str):
            self.observe = (self.observe,)
        if not isinstance(self.observe, (list, tuple)) or any(o not in OBSERVABLE for o in self.observe):
            raise ValueError(f"model.observe must list signals from {list(OBSERVABLE)}; got {self.observe!r}")
        if len(set(self.observe)) != len(self.observe):
            raise ValueError(f"model.observe lists a signal twice: {list(self.observe)}")
        self.observe = tuple(self.observe)
        fill = {
            "obs_nominal": tuple(float(cls.x0[cls.output_index]) for _ in self.observe),
            "obs_scale": tuple(self.e_scale for _ in self.observe),
        }
        for f, default in fill.items():  # unset or empty (the defaults of a config without observed signals)
            given = getattr(self, f)
            v = tuple(float(x) for x in (default if given is None or len(given) == 0 else given))
            if len(v) != len(self.observe) or not all(math.isfinite(x) for x in v):
                raise ValueError(f"model.{f} must be {len(self.observe)} finite numbers ({self.observe}); got {v!r}")
            setattr(self, f, v)
        if min(self.obs_scale, default=1.0) <= 0:
            raise ValueError(f"model.obs_scale must be positive; got {self.obs_scale}")

    @property
    def plant_class(self):
        """The :class:`~ctxctrl.plants.PlantClass` the controller is for."""
        return _plants.get(self.plant)  # justified: the config's (and its checkpoint's) class name, resolved

    @property
    def n_inputs(self) -> int:
        """Inputs of the class: the head's channels; the token is ``1 + n_inputs`` wide."""
        return len(self.u_nominal)

    @property
    def token_width(self) -> int:
        """Channels of a token: the error, the inputs, the observed signals."""
        return 1 + self.n_inputs + len(self.observe)

    @property
    def scheduled(self) -> bool:
        """Whether the Transformer schedules the integral gain (``ki_schedule`` > 1)."""
        return self.ki_schedule > 1.0

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerConfig":
        return from_plain_dict(cls, _plants.with_format_default(d), "model")

    @classmethod
    def from_checked_dict(cls, d, what: str = "model") -> "ControllerConfig":
        """A config from a plain dict (a config file, a checkpoint) checked before any model is built: known
        settings, sizes within :data:`~ctxctrl.core.validation.MAX_SIZE`, ``n_embd`` a multiple of ``n_head``, a finite
        ``e_scale`` > 0 and at most :data:`~ctxctrl.core.validation.MAX_MODEL_PARAMETERS` weights (roughly);
        ValueError naming the setting otherwise."""
        if not isinstance(d, dict):
            raise ValueError(f"{what} must be a table of model settings; got {type(d).__name__}")
        if d.get("e_scale") is not None:  # __post_init__ checks > 0 only, and fails on a non-number
            check_number("model.e_scale (output unit)", d["e_scale"], 0.0, low_open=True)
        config = from_plain_dict(
            cls, _plants.with_format_default(d), "model"
        )  # builds no model: a dataclass of settings
        n_layer, n_embd, d_mlp = config.n_layer, config.n_embd, config.d_mlp
        weights = n_layer * (4 * n_embd * n_embd + 2 * n_embd * d_mlp)
        if weights > MAX_MODEL_PARAMETERS:
            raise ValueError(
                f"{what}: n_layer={n_layer}, n_embd={n_embd}, d_mlp={d_mlp} make about {weights:.3g} "
                f"weights; at most {MAX_MODEL_PARAMETERS:.3g} are allowed"
            )
        return config


class ContextualTransformer(nn.Module):
    """Decoder-only Transformer: tokens ``(B, T, token_width)`` -> outputs ``(B, T, n_u + s)`` (zero-initialised head):
    ``o`` on the first ``n_u`` channels, and with a scheduled integral gain (``s = 1``) the schedule ``g`` from a head
    of its own (zero-initialised too, so that it can have its own step size in training) last."""

    def __init__(self, config: ControllerConfig):
        super().__init__()
        self.config = config
        self.wte = nn.Linear(config.token_width, config.n_embd)  # embedding of (e, u_{k-1}, obs), normalised
        self.h = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(config.n_embd)
        self.head = nn.Linear(config.n_embd, config.n_inputs)
        self.schedule = nn.Linear(config.n_embd, 1) if config.scheduled else None
        self.apply(self._init_weights)
        for name, p in self.named_parameters():  # GPT-2 scaled init of the residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * config.n_layer))
        for head in (self.head, self.schedule):
            if head is not None:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            nn.init.zeros_(module.bias)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Whole sequence (teacher forcing / recompute): ``(B, T, token_width) -> (B, T, n_u + s)``."""
        x = self.wte(tokens)  # (B, T, C)
        for block in self.h:
            x = block(x)
        return self._out(x, tokens[..., :1])

    def _out(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Head with the skip of the normalised error ``e (..., 1)`` on the ``o`` channels: ``(..., C) ->
        (..., n_u + s)``."""
        x = self.ln_f(x)
        o = self.head(x) + e
        return o if self.schedule is None else torch.cat((o, self.schedule(x)), dim=-1)

    def new_cache(self, batch: int, slots: int | None = None, fixed_shape: bool = False) -> KVCache:
        """Empty KV cache for ``batch`` sequences (``slots`` default ``n_ctx``), filled by :meth:`step`."""
        c = self.config
        return KVCache.empty(
            c.n_layer, batch, c.n_head, c.n_embd // c.n_head, slots or c.n_ctx, c.n_ctx, self.slopes(), fixed_shape
        )

    def slopes(self) -> torch.Tensor:
        """The heads' ALiBi slopes ``(H,)`` in the model's dtype."""
        return self.h[0].attn.slopes.to(self.wte.weight.dtype)

    def step(self, token: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """One sample with the KV cache: ``(B, token_width) -> (B, n_u + s)``; writes the sample into ``cache``
        (advanced by the caller)."""
        x = self.wte(token)  # (B, C)
        for layer, block in enumerate(self.h):
            x = block.step(x, cache, layer)
        return self._out(x, token[:, :1])  # (B, n_u + s)


#: the PID layer's state entries, in the order :class:`DeployableStep` takes and returns them
PID_STATE = ("sum", "prev", "origin")


class PIDLayer(nn.Module):
    """Learned PID on the Transformer's output, one (Kp, Ki, Kd) per input channel (3 n_u parameters).

    ``Δu_k = Kp (o_k - c) + Ki sum_{j<=k} m_j ẽ_j + Kd (o_k - o_{k-1})`` in units of ``u_scale``: the proportional and
    derivative terms act on the Transformer's output ``o``, the integral term on the normalised tracking error ``ẽ = e
    / e_scale`` itself, each sample's increment scaled by ``m_j = R**tanh(g_j)`` from the Transformer's schedule
    channel ``g`` (``config.ki_schedule`` R; ``m = 1`` without one). Scheduling the increment, not the sum, keeps the
    input continuous when the factor moves (velocity form). The integral of the *error* makes the loop offset-free by
    construction: a steady state (constant input and context, hence constant ``o``) forces ``Ki ẽ = 0``, i.e. zero
    tracking error, whatever the network has learned (``m > 0``); and both inputs integrate the same error, so they
    cannot drift apart along the plant's two-input/one-output null direction. (The paper's layer integrates ``o``; its
    steady offset is then whatever ``o`` settles to.)

    ``c`` (``bumpless``; else 0) is the Transformer's output for the resting token ``(0, u_{-1})``, given by
    the caller per episode: at rest (zero error, the input held) every token is that token, so every output
    is ``c`` (attention over identical keys and values returns the value, whatever the ALiBi weights) and
    ``Δu = 0`` at every sample: switching the controller on does not move the plant. From any other start
    the proportional term acts on how far the context is from rest. The untrained controller (``o = ẽ``,
    see the Transformer's skip) is a PI either way.
    """

    def __init__(self, config: ControllerConfig):
        super().__init__()
        self.kp = nn.Parameter(torch.tensor(config.kp_init))
        self.ki = nn.Parameter(torch.tensor(config.ki_init))
        self.kd = nn.Parameter(torch.tensor(config.kd_init))
        self.n_inputs = config.n_inputs
        self.log_range = math.log(config.ki_schedule) if config.scheduled else None  # ln R; None: fixed gains

    def factor(self, out: torch.Tensor) -> torch.Tensor:
        """The schedule's factor ``m (..., 1)`` in ``[1/R, R]`` from the Transformer's ``out (..., n_u + s)``; ones
        without a schedule."""
        if self.log_range is None:
            return torch.ones_like(out[..., :1])
        return torch.exp(self.log_range * torch.tanh(out[..., self.n_inputs :]))

    def _split(self, out: torch.Tensor, e: torch.Tensor) -> tuple:
        """The Transformer's ``out (..., n_u + s)`` and ``ẽ (..., 1)`` -> ``o (..., n_u)`` and the scheduled
        increment ``m ẽ (..., 1)`` (without a schedule ``ẽ`` itself: no multiply by ones in the fixed-gain graph)."""
        o = out[..., : self.n_inputs]
        return (o, e) if self.log_range is None else (o, self.factor(out) * e)

    def forward(self, out: torch.Tensor, e: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """Whole sequence ``out (B, T, n_u + s)``, ``ẽ (B, T, 1)``, ``c (B, n_u)`` -> ``Δu (B, T, n_u)``; no
        derivative kick at k=0."""
        o, e = self._split(out, e)
        prev = torch.cat((o[:, :1], o[:, :-1]), dim=1)
        return self.kp * (o - origin[:, None]) + self.ki * e.cumsum(dim=1) + self.kd * (o - prev)

    def step(self, out: torch.Tensor, e: torch.Tensor, state: dict) -> torch.Tensor:
        """One sample ``out (B, n_u + s)``, ``ẽ (B, 1)`` -> ``Δu (B, n_u)``; ``state`` holds the (scheduled) error
        sum ``(B, 1)``, the previous output ``(B, n_u)`` (NaN before the first sample: no derivative kick) and
        ``c`` as ``origin (B, n_u)``."""
        o, e = self._split(out, e)
        prev = torch.where(state["prev"].isnan(), o, state["prev"])
        state["sum"] = state["sum"] + e
        state["prev"] = o
        return self.kp * (o - state["origin"]) + self.ki * state["sum"] + self.kd * (o - prev)


class ContextualControllerModel(nn.Module):
    """Tokens from ``(e_k, u_{k-1})``, Transformer, PID layer -> ``u_k`` in the class's input units."""

    def __init__(self, config: ControllerConfig):
        super().__init__()
        self.config = config
        self.transformer = ContextualTransformer(config)
        self.pid = PIDLayer(config)
        self.register_buffer("u_nominal", torch.tensor(config.u_nominal), persistent=False)
        self.register_buffer("u_scale", torch.tensor(config.u_scale), persistent=False)
        self.register_buffer("obs_nominal", torch.tensor(config.obs_nominal), persistent=False)
        self.register_buffer("obs_scale", torch.tensor(config.obs_scale), persistent=False)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def tokens(self, e: torch.Tensor, u_prev: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised tokens: ``e (...,)`` (output unit), ``u_prev (..., n_u)`` and the observed signals ``obs (...,
        n_obs)`` (``config.observe``; None when it is empty) -> ``(..., token_width)``."""
        parts = [(e / self.config.e_scale)[..., None], (u_prev - self.u_nominal) / self.u_scale]
        if self.config.observe:
            if obs is None:
                raise ValueError(f"this controller's token carries {list(self.config.observe)}: pass obs")
            parts.append((obs - self.obs_nominal) / self.obs_scale)
        return torch.cat(parts, dim=-1)

    def origin(self, u_init: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        """The PID layer's ``c (B, n_u)``: the Transformer's output for the resting token ``(0, u_{-1}, obs)``, the
        observed signals ``obs (B, n_obs)`` as at rest (zero when ``config.bumpless`` is off)."""
        if not self.config.bumpless:
            return torch.zeros_like(u_init)
        obs = None if obs is None else obs[:, None]
        rest = self.transformer(self.tokens(torch.zeros_like(u_init[:, :1]), u_init[:, None], obs))  # (B, 1, n_u + s)
        return rest[:, 0, : self.config.n_inputs]

    def forward(
        self, e: torch.Tensor, u_prev: torch.Tensor, u_init: torch.Tensor, obs: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Teacher-forced: errors ``e (B, T)``, previous inputs ``u_prev (B, T, n_u)``, ``u_{-1} (B, n_u)``, observed
        signals ``obs (B, T, n_obs)`` (rest at the first sample's) -> ``u (B, T, n_u)``."""
        tokens = self.tokens(e, u_prev, obs)
        o = self.transformer(tokens)
        origin = self.origin(u_init, None if obs is None else obs[:, 0])
        return u_init[:, None] + self.u_scale * self.pid(o, tokens[..., :1], origin)

    def start(
        self,
        u_init: torch.Tensor,
        slots: int | None = None,
        fixed_shape: bool = False,
        kernels: AttentionKernels = EAGER_KERNELS,
    ) -> dict:
        """Incremental state (KV cache, PID sums) for a batch starting from ``u_{-1} = u_init (B, n_u)``.

        ``slots``: KV-cache length, default ``n_ctx``; training needs one slot per sample of the episode.
        ``fixed_shape``: every step has the same shapes (compilable: ``ContextualController(compile=True)``).
        ``kernels``: the attention kernels the cache calls (:func:`~ctxctrl.model.kv_cache.compiled_kernels` for the
        fused ones). With observed signals (``config.observe``) the PID origin is None until the first sample, whose
        observation is the rest it is measured from.
        """
        pid = {
            "sum": torch.zeros_like(u_init[:, :1]),
            "prev": torch.full_like(u_init, float("nan")),
            "origin": None if self.config.observe else self.origin(u_init),
        }
        cache = self.transformer.new_cache(u_init.shape[0], slots, fixed_shape)
        cache.kernels = kernels
        return {"cache": cache, "pid": pid, "u_init": u_init}

    def settle_origin(self, state: dict, obs: torch.Tensor | None) -> None:
        """Give ``state`` its PID origin at the first sample of a controller with observed signals: the observation
        ``obs (B, n_obs)`` of that sample is the rest the origin is measured from (:meth:`start` leaves it None). The
        one place the eager, compiled and traced steps set it."""
        if state["pid"]["origin"] is None:
            state["pid"]["origin"] = self.origin(state["u_init"], obs)

    def step(self, e: torch.Tensor, u_prev: torch.Tensor, state: dict, obs: torch.Tensor | None = None) -> torch.Tensor:
        """One sample: ``e_k (B,)``, the applied ``u_{k-1} (B, n_u)`` and the observed signals ``obs (B, n_obs)``
        (``config.observe``) -> ``u_k (B, n_u)`` (the class's input units).

        ``u_k`` is before saturation; the caller saturates it and passes the applied value back next sample.
        """
        state["cache"].advance()
        return self.step_advanced(e, u_prev, state, obs)

    def step_advanced(
        self, e: torch.Tensor, u_prev: torch.Tensor, state: dict, obs: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:meth:`step` once the cache has moved to the new sample: tensors in, tensors out, no Python
        bookkeeping of its own past the first sample, so that it can be compiled once for every sample
        (``ContextualController(compile=True)``, :class:`DeployableStep`)."""
        self.settle_origin(state, obs)
        token = self.tokens(e, u_prev, obs)
        o = self.transformer.step(token, state["cache"])
        return state["u_init"] + self.u_scale * self.pid.step(o, token[:, :1], state["pid"])


def add_gain_schedule(model: ContextualControllerModel, ki_schedule: float) -> ContextualControllerModel:
    """A copy of the unscheduled ``model`` whose integral gain the Transformer schedules within ``[1/R, R]``, R =
    ``ki_schedule``: the schedule head starts at zero, so the factor is 1 at every sample and the copy controls
    exactly as ``model`` does until it is trained (a fine-tune's start). ValueError for a ``model`` that
    schedules already."""
    if model.config.scheduled:
        raise ValueError(f"the model schedules its integral gain already (ki_schedule {model.config.ki_schedule:g})")
    like = next(model.parameters())
    scheduled = ContextualControllerModel(replace(model.config, ki_schedule=ki_schedule)).to(like)  # dtype, device
    missing, unexpected = scheduled.load_state_dict(model.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("transformer.schedule.") for k in missing), (missing, unexpected)
    return scheduled


def add_observed(model: ContextualControllerModel, observe: tuple) -> ContextualControllerModel:
    """A copy of ``model`` (a paper token, ``config.observe`` empty) whose token also carries the signals ``observe``
    (:data:`OBSERVABLE`): their embedding columns start at zero, so the copy controls exactly as ``model`` does until
    it is trained (a fine-tune's start). ValueError for a ``model`` that observes signals already."""
    if model.config.observe:
        raise ValueError(f"the model observes {list(model.config.observe)} already")
    like = next(model.parameters())
    config = replace(model.config, observe=tuple(observe), obs_nominal=None, obs_scale=None)
    config._check_observe(config.plant_class)
    observed = ContextualControllerModel(config).to(like)  # dtype, device
    state = model.state_dict()
    width = model.config.token_width
    weight = torch.zeros_like(observed.transformer.wte.weight)
    weight[:, :width] = state["transformer.wte.weight"]
    state["transformer.wte.weight"] = weight  # (n_embd, token_width): the new columns zero
    observed.load_state_dict(state)
    return observed


class DeployableStep(nn.Module):
    """The controller's step as a pure function of tensors, for compilers and exporters (ONNX, inductor).

    ``forward(e (B,), u_prev (B, n_u), u_init (B, n_u), keys, values (L, B, H, n_ctx, hd), pid_sum (B, 1),
    pid_prev (B, n_u), pid_origin (B, n_u), t (), [obs (B, n_obs)])`` -> ``(u (B, n_u), keys, values, pid_sum, pid_prev,
    pid_origin)``, ``obs`` only for a controller with observed signals (``config.observe``):
    sample ``t`` (0, 1, ...) with the ring buffers and PID state of the samples before it; the returned
    buffers feed sample ``t + 1``. Start from zero buffers, ``pid_sum = 0``, ``pid_prev = NaN`` and
    ``pid_origin`` from :meth:`ContextualControllerModel.origin`, or, ``standalone``, NaN: the graph then
    computes it (for users without ctxctrl; a one-token forward more per sample). It calls the same
    :meth:`ContextualControllerModel.step_advanced` as training and deployment (one implementation).
    """

    def __init__(self, model: ContextualControllerModel, standalone: bool = False):
        super().__init__()
        self.model, self.standalone = model, standalone

    def forward(self, e, u_prev, u_init, keys, values, pid_sum, pid_prev, pid_origin, t, *obs):
        obs = obs[0] if obs else None
        if self.standalone:
            pid_origin = torch.where(pid_origin.isnan(), self.model.origin(u_init, obs), pid_origin)
        cache = KVCache(
            keys, values, self.model.config.n_ctx, self.model.transformer.slopes(), fixed_shape=True, functional=True
        )  # each step returns new buffers
        cache.advance(t)
        pid = dict(zip(PID_STATE, (pid_sum, pid_prev, pid_origin)))
        u = self.model.step_advanced(e, u_prev, {"cache": cache, "pid": pid, "u_init": u_init}, obs)
        return (u, cache.keys, cache.values, *(pid[k] for k in PID_STATE))
