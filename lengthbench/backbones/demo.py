"""DeMo (Zhang et al., NeurIPS 2024; fudan-zvg/DeMo) as a lengthbench backbone, in pure PyTorch.

The model composes the scene encoder ``DeMoSceneEncoder`` (``modules/demo_encoder.py``, shared
with TaPD's TBM) as ``encoder`` and adds the decoder. State-dict names are DeMo's
``ModelForecast`` names (``hist_embed_mlp``, ``hist_embed_mamba``, ``norm_f``, ``lane_embed``,
``pos_embed``, ``blocks``, ``norm``, ``actor_type_embed``, ``lane_type_embed``, ``dense_predictor``,
``time_embedding_mlp``, ``time_decoder``): the encoder's keys are written without the ``encoder.``
of the module path and read back under it (state-dict hooks), so an official checkpoint loads
with ``strict=True`` into the ``paper`` size, and so does every checkpoint written before the
encoder became a module (``load_demo_state_dict`` also strips ``net.`` and spreads single norms
over length-specific ones).

Length-specific norms (``DeMoConfig.norm_lengths``, TaPD's OAF): the encoder's norms become
``LengthNorm`` — ``norm_f`` (RMSNorm after the agent Mamba), ``norm1``/``norm2`` of each scene
block and the final scene ``norm``; the Mamba blocks' own pre-norms and the whole decoder stay
shared. TaPD's public code instead makes *one* LayerNorm per length serve every norm of all five
scene blocks and the final norm (``norm{L}``); we keep DeMo's separate per-block norms and make
each length-specific, so that with one length the network is exactly DeMo and a DeMo checkpoint
initialises every length's norms. (The difference is 10 extra LayerNorms per length, 2.5k
parameters each at D=128.)

Deliberate choices, documented:
* Initialisation (``DeMoConfig.ssm_init``). DeMo's ``ModelForecast.initialize_weights`` applies
  Xavier-uniform with zero bias to *every* ``nn.Linear`` of the model after the Mamba layers are
  built, so it also overwrites each Mamba's Δ projection ``dt_proj`` (encoder and decoder
  alike); A_log = log(1..S) and D = 1 stay Mamba's. This is the default, ``ssm_init="demo"``.
  ``ssm_init="mamba"`` re-applies Mamba's own Δ init afterwards (bias = softplus⁻¹ of a
  log-uniform draw in [1e-3, 0.1], weight U(±rank^-½); ``Mamba.reset_ssm_parameters``). What it
  does to the scan: each step multiplies the state by exp(Δ·A), A = −1 … −S, so a small Δ keeps
  exp(ΔA) near 1 (long memory) and a large Δ forgets within a few steps. The Δ measured at
  initialisation under each option is in ``DeMoConfig``'s docstring.
* The lane encoder keeps DeMo's BatchNorm (its statistics include padded lanes in training).
* Losses are DeMo's, with target masks applied (``lengthbench.backbones.losses``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, Sequence

import torch
from torch import Tensor

from ..core.registry import register_backbone
from ..data.sample import AGENT_TYPE_IDS
from . import losses
from .base import (
    Backbone,
    DecoderOutput,
    LaneEncoding,
    ObsLen,
    SceneEncoding,
    init_linear_and_norms_,
    norm_len_tensor,
    resolve_lengths,
    sized_config,
)
from .layers.mamba import SSMInit, apply_ssm_init
from .layers.mlp import mlp
from .layers.time_decoder import TimeDecoder
from .modules.demo_encoder import DeMoEncoderConfig, DeMoSceneEncoder, history_features

__all__ = ["DeMoConfig", "SSMInit", "CONFIGS", "DeMo", "DeMoSceneEncoder", "DeMoEncoderConfig", "build_demo",
           "history_features", "load_demo_state_dict", "OTHER_AGENT_TYPE"]


# DeMo's combined actor type "other" (static, background, construction, riderless bicycle, unknown).
OTHER_AGENT_TYPE = AGENT_TYPE_IDS["unknown"]


@dataclass(frozen=True)
class DeMoConfig(DeMoEncoderConfig):
    """Sizes of a DeMo backbone. ``paper`` = DeMo's released model (5,902,448 parameters).

    The scene encoder's fields come from ``DeMoEncoderConfig`` (``encoder_config()`` gives that
    part); the rest sizes the decoder. ``norm_lengths``: the training lengths that get their own
    encoder norms (empty or one length = ordinary norms). ``hz`` sets the state queries' times
    t = 1/hz … T_f/hz seconds; ``steps_per_query`` (s, DeMo: 1) makes each state query stand for s
    future steps (T_f/s queries at t = s/hz, 2s/hz, …; ``layers.time_decoder``).

    ``ssm_init`` — how every Mamba's Δ projection (``dt_proj``) starts; the selective scan updates
    ``h_t = exp(Δ_t·A)·h_{t−1} + Δ_t·B_t·x_t`` with A = −1 … −S and Δ = softplus(dt_proj(·)), so
    the initial Δ sets how many steps a state remembers (about 1/(Δ·|A|)):

    * ``"demo"`` (default; DeMo's released code): Xavier-uniform weight, **zero bias**, as DeMo's
      blanket Linear init leaves it. Δ ≈ softplus(0) = 0.69 (measured in a forward pass at
      init, ``paper`` and ``small`` sizes, encoder and decoder: median 0.69, 5–95 % 0.61–0.78), so
      exp(ΔA) ≈ 0.50 per step for the slowest state (A = −1) and 1.5e-5 for A = −16: **short
      memory** at init, a state forgets within 1–2 steps (the 4-wide causal conv and learning a
      smaller Δ give the longer context).
    * ``"mamba"``: Mamba's own init re-applied after the Xavier pass — bias = softplus⁻¹ of a
      log-uniform draw in [1e-3, 0.1], weight U(±rank^-½). Δ median 0.010 (5–95 %
      0.0012–0.085), so exp(ΔA) ≈ 0.99 per step for A = −1 (time constant ≈ 100 steps, more
      than the 50-step history) and ≈ 0.85 for A = −16 (≈ 6 steps): **long memory** at init.
    """

    state_cross: int = 2
    state_mamba: int = 2
    mode_cross: int = 3
    mode_self: int = 3
    hybrid_cross: int = 3
    hybrid_self: int = 3
    hybrid_mode_self: int = 3
    hybrid_mamba: int = 2
    head_hidden: int = 256
    dense_hidden: int = 64
    t_fut: int = 60
    num_modes: int = 6
    hz: int = 10
    steps_per_query: int = 1
    ssm_init: SSMInit = SSMInit.DEMO

    # added on 2026-12-24: at 1 (DeMo) the field is left out of the config hash, so records of
    # DeMo's own sizes made before it keep their hash (``engine.runner.model_configs``)
    HASH_NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"steps_per_query": 1}

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("hidden", "t_fut", "num_modes", "hz", "d_state", "d_conv", "expand", "steps_per_query"):
            if getattr(self, name) < 1:
                raise ValueError(f"DeMoConfig: {name} must be positive, got {getattr(self, name)}")
        object.__setattr__(self, "ssm_init", SSMInit.parse(self.ssm_init, "DeMoConfig: ssm_init"))


CONFIGS: dict[str, DeMoConfig] = {
    "paper": DeMoConfig(),
    # CPU-friendly: same structure, one block where DeMo has several (two in the encoders), half the
    # width, a narrower Mamba (expand 1, 8 states: the sequential scan dominates CPU time) and no
    # attention-probability dropout (its mask over the 360 hybrid tokens is costly on CPU).
    "small": DeMoConfig(
        hidden=64, num_heads=4, attn_dropout=0.0, agent_blocks=2, scene_blocks=2, state_cross=1, state_mamba=1,
        mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1, hybrid_mode_self=1, hybrid_mamba=1,
        d_state=8, expand=1,
        embed_hidden=32, lane_hidden=(64, 128), head_hidden=128, dense_hidden=32,
    ),
    # The ``bench`` preset's size: ``small``'s structure at a quarter of DeMo's width, one agent and
    # one scene block, no dropout (a small model, so that a 10-method x 3-seed sweep trained towards
    # convergence is a matter of days on 2 CPU cores, docs/benchmark.md), and **one state query per 5 future steps**
    # (``steps_per_query=5``: 12 state queries and 6 x 12 hybrid tokens for AV2's 60 steps, 6 and
    # 36 for AV1's 30; not in DeMo). At this width the 6 x 60 hybrid tokens were most of the step
    # (decoder 0.09 of a 0.15 s forward at batch 32); with 5 steps per query an Ori step at batch 32
    # on 1 thread is 0.10-0.11 s instead of 0.22 s (benchmarks/bench_compact_step.py, Dec 24).
    "compact": DeMoConfig(
        hidden=16, num_heads=2, dropout=0.0, attn_dropout=0.0, drop_path=0.0, agent_blocks=1, scene_blocks=1,
        state_cross=1, state_mamba=1, mode_cross=1, mode_self=1, hybrid_cross=1, hybrid_self=1,
        hybrid_mode_self=1, hybrid_mamba=1, d_state=8, expand=1,
        embed_hidden=16, lane_hidden=(16, 32), head_hidden=32, dense_hidden=16, steps_per_query=5,
    ),
}


class DeMo(Backbone):
    """DeMo: Mamba agent encoder + PointNet lanes + transformer scene encoder (``encoder``) +
    decoupled-query decoder."""

    def __init__(self, config: DeMoConfig) -> None:
        super().__init__()
        c = self.config = config
        self.hidden_dim, self.num_modes, self.t_fut = c.hidden, c.num_modes, c.t_fut
        dim = c.hidden
        ssm = dict(d_state=c.d_state, d_conv=c.d_conv, expand=c.expand, dt_rank=c.dt_rank)
        self.encoder = DeMoSceneEncoder(c.encoder_config())
        self._encoder_names = frozenset(key.split(".", 1)[0] for key in self.encoder.state_dict())
        self.register_state_dict_post_hook(_flatten_encoder_keys)
        self.register_load_state_dict_pre_hook(_nest_encoder_keys)
        self.dense_predictor = mlp(dim, c.head_hidden, 2 * c.t_fut)
        self.time_embedding_mlp = mlp(1, c.embed_hidden, dim)
        self.time_decoder = TimeDecoder(
            dim, c.num_heads, c.t_fut, c.num_modes, state_cross=c.state_cross, state_mamba=c.state_mamba,
            mode_cross=c.mode_cross, mode_self=c.mode_self, hybrid_cross=c.hybrid_cross,
            hybrid_self=c.hybrid_self, hybrid_mode_self=c.hybrid_mode_self, hybrid_mamba=c.hybrid_mamba,
            mlp_ratio=c.mlp_ratio, qkv_bias=c.qkv_bias, dropout=c.dropout, attn_dropout=c.attn_dropout,
            drop_path=c.drop_path,
            head_hidden=c.head_hidden, dense_hidden=c.dense_hidden, steps_per_query=c.steps_per_query, **ssm,
        )
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        self.encoder.reset_type_embeddings()
        init_linear_and_norms_(self)  # DeMo's blanket Xavier pass: every Linear, dt_proj included
        apply_ssm_init(self, self.config.ssm_init)

    # ------------------------------------------------------------------ encoder
    def encode_lanes(self, batch: dict) -> LaneEncoding:
        return self.encoder.encode_lanes(batch)

    def encode(self, batch: dict, obs_len: ObsLen, lanes: LaneEncoding | None = None,
               norm_len: ObsLen | None = None) -> SceneEncoding:
        """Encode the scene from the newest ``obs_len`` history steps (int or LongTensor ``[B]``),
        normalised with the norms of ``norm_len`` (default: ``obs_len``)."""
        pos = batch["agent_hist_pos"]
        lengths, host = resolve_lengths(obs_len, pos.shape[0], pos.shape[2], pos.device)
        norms = None if norm_len is None else norm_len_tensor(norm_len, pos.shape[0], pos.device)
        return self.encoder(batch, lengths, lanes, norm_len=norms, host_lengths=host)

    # ------------------------------------------------------------------ decoder
    def decode(self, encoding: SceneEncoding, return_attention: bool = False) -> DecoderOutput:
        scene = encoding.tokens
        batch_size, agents = encoding.agent_tokens.shape[:2]
        others = self.dense_predictor(encoding.agent_tokens[:, 1:]).view(batch_size, agents - 1, self.t_fut, 2)
        stride = self.config.steps_per_query  # each state query stands for its last step's time
        steps = torch.arange(self.t_fut // stride, device=scene.device, dtype=scene.dtype) + 1
        times = steps * stride / self.config.hz
        queries = self.time_embedding_mlp(times.unsqueeze(-1)).unsqueeze(0).expand(batch_size, -1, -1)
        out = self.time_decoder(queries, scene, ~encoding.key_mask, return_attention=return_attention)
        return DecoderOutput(
            traj=out["traj"], logits=out["logits"], scale=out["scale"], mode_traj=out["mode_traj"],
            mode_logits=out["mode_logits"], mode_scale=out["mode_scale"], dense_traj=out["dense_traj"],
            others_traj=others, mode_tokens=out["mode_tokens"], attention=out["attention"],
        )

    # ------------------------------------------------------------------ loss
    def loss(self, batch: dict, output: DecoderOutput) -> dict[str, Tensor]:
        """DeMo's eight loss terms (all weight 1), their sum ``"total"``, and ``"final_nll"``.

        Focal target: ``agent_fut_pos[:, 0]`` (the frame's origin is the focal agent's last observed
        position, so it is already relative), masked by ``agent_fut_valid[:, 0]``. Other agents:
        future minus their own last observed position, masked by ``agent_fut_valid``, by being a
        real agent valid at the last observed step, and — as DeMo's ``target_mask``
        (``av2_dataset.py``: ``attr[:, -1] != 3``) — by not being of the combined type "other"
        (``OTHER_AGENT_TYPE``: static, background, construction, riderless bicycle, unknown).
        DeMo's AV1 loader has no such filter; lengthbench's AV1 agents are all type 0, so it
        changes nothing there.

        ``"final_nll"`` is **not** part of ``"total"``: the Laplace NLL of the final head's best mode
        alone (``final_laplace`` without its 0.5 × soft cross-entropy), a pure regression NLL that
        can go negative — what LaKD's soft mask gates on (its L_reg).
        """
        target, valid = batch["agent_fut_pos"][:, 0], batch["agent_fut_valid"][:, 0].bool()
        best = losses.best_mode(output.mode_traj, target, valid)
        best_final = losses.best_mode(output.traj, target, valid)

        hist_pos, hist_valid = batch["agent_hist_pos"][:, 1:], batch["agent_hist_valid"][:, 1:].bool()
        others_target = batch["agent_fut_pos"][:, 1:] - hist_pos[:, :, -1:]
        others_valid = (batch["agent_fut_valid"][:, 1:].bool() & hist_valid[:, :, -1:]
                        & batch["agent_mask"][:, 1:, None].bool()
                        & (batch["agent_type"][:, 1:, None] != OTHER_AGENT_TYPE))
        terms = {
            "dense_reg": losses.masked_smooth_l1(output.dense_traj, target, valid),
            "mode_reg": losses.wta_smooth_l1(output.mode_traj, target, best, valid),
            "mode_cls": losses.mode_cross_entropy(output.mode_logits, best),
            "final_reg": losses.wta_smooth_l1(output.traj, target, best_final, valid),
            "final_cls": losses.mode_cross_entropy(output.logits, best_final),
            "others_reg": losses.masked_smooth_l1(output.others_traj, others_target, others_valid),
            "mode_laplace": losses.laplace_nll(output.mode_traj, output.mode_scale, output.mode_logits, target, valid),
            "final_laplace": losses.laplace_nll(output.traj, output.scale, output.logits, target, valid),
        }
        terms["total"] = sum(terms.values())
        with torch.no_grad():  # a diagnostic, not trained on
            terms["final_nll"] = losses.laplace_nll(output.traj, output.scale, output.logits, target, valid,
                                                    soft_weight=0.0)
        return terms


def _flatten_encoder_keys(module: DeMo, state_dict: dict, prefix: str, local_metadata: dict) -> None:
    """State-dict post hook: ``<prefix>encoder.<key>`` is written as ``<prefix><key>`` (DeMo's names),
    in the same order. This module's keys are the newest entries of ``state_dict`` when it runs."""
    nested = prefix + "encoder."
    own = [(key, state_dict.pop(key)) for key in [k for k in state_dict if k.startswith(prefix)]]
    for key, value in own:
        state_dict[prefix + key[len(nested):] if key.startswith(nested) else key] = value


def _nest_encoder_keys(module: DeMo, state_dict: dict, prefix: str, local_metadata: dict, strict: bool,
                       missing_keys: list, unexpected_keys: list, error_msgs: list) -> None:
    """Load-state-dict pre hook: DeMo's flat encoder keys are read into ``encoder`` (keys already
    under ``encoder.`` are taken as they are)."""
    for key in [k for k in state_dict if k.startswith(prefix)]:
        if key[len(prefix):].split(".", 1)[0] in module._encoder_names:
            state_dict[prefix + "encoder." + key[len(prefix):]] = state_dict.pop(key)


def load_demo_state_dict(backbone: DeMo, state_dict: Mapping[str, Tensor], strict: bool = True):
    """Load a DeMo checkpoint's weights (``ModelForecast`` names) into ``backbone``.

    Accepts the raw Lightning ``state_dict`` (keys ``net.*``; other keys are dropped, as DeMo's
    ``load_from_checkpoint`` does) or the bare model's. A single norm weight ``[D]`` is copied to
    every length of a length-specific ``LengthNorm`` (``[K, D]``). Returns ``load_state_dict``'s result.
    """
    if any(k.startswith("net.") for k in state_dict):
        state_dict = {k[len("net."):]: v for k, v in state_dict.items() if k.startswith("net.")}
    own = backbone.state_dict()
    mapped: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        target = own.get(key)
        if target is not None and target.dim() == value.dim() + 1 and target.shape[1:] == value.shape:
            value = value.unsqueeze(0).expand_as(target).clone()
        mapped[key] = value
    return backbone.load_state_dict(mapped, strict=strict)


@register_backbone("demo")
def build_demo(config: str | DeMoConfig = "paper", t_fut: int | None = None,
               norm_lengths: Sequence[int] | None = None) -> DeMo:
    """Build DeMo from a named size (``"paper"``, ``"small"``) or a ``DeMoConfig``.

    ``t_fut`` (60 for AV2, 30 for AV1) and ``norm_lengths`` override the config's when given.
    """
    return DeMo(sized_config(config, CONFIGS, "DeMo", t_fut=None if t_fut is None else int(t_fut),
                             norm_lengths=None if norm_lengths is None else tuple(norm_lengths)))
