"""The Decision Transformer: return-to-go, state and action tokens through a causal transformer.

The model knows nothing about chemistry. It sees float return vectors ``R̂_t`` [R], float state
vectors ``s_t`` [D] and action ids ``a_t`` in ``0..num_actions-1``, and predicts the next action
from one token per step (the ``"single"`` layout; a checkpoint of another is an error at load):

    token_t = LayerNorm(embed(R̂_t) + embed(s_t) + embed(a_{t-1}) + 2 embed(t))    [B, T, H]

with a learned BOS id (``num_actions``) as the action before a window's first step. The
original Decision Transformer's three tokens a step make sequences three times as long for a
worse model per minute of training (docs/levers.md, "Token layout").

``return_dim = 0`` is a return-free model (a prior). With ``return_dropout`` p > 0 training
replaces a sequence's return embedding by a learned null embedding with probability p, which
also gives the unconditional half of classifier-free guidance (``generation_step``).

The transformer is this module's own (pre-LayerNorm GPT-2 blocks, as in nanoGPT), one code
path for training, scoring, cached rollouts and guidance. Time is a learned timestep embedding,
not a position one: a training window starts at an arbitrary step, so its token 0 means
nothing, and a step gets the same embedding in a window and in a long cached rollout.

A checkpoint directory (``save_pretrained``: ``config.json``, with the training code's
``metadata``, and ``model.safetensors``) is read back by :func:`dt.train.checkpoint.load_model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import PretrainedConfig, PreTrainedModel
from transformers.utils import ModelOutput

from dt.data.sequences import IGNORE_INDEX

MODEL_TYPE = "moldt_decision_transformer"
TOKEN_LAYOUT = "single"  # one token per step, the one layout (recorded in config.json)
MODEL_VERSION = 2  # 2: own transformer blocks (1: transformers' GPT2Model backbone)


class DecisionTransformerConfig(PretrainedConfig):
    """Configuration of :class:`DecisionTransformerModel`.

    Args:
        state_dim: size D of a state feature vector.
        num_actions: size of the action vocabulary (ids ``0..num_actions-1``; STOP is one of them).
        return_dim: size R of a return-to-go vector (one per objective); 0: a return-free prior.
        hidden_size: width H of every token embedding and of the blocks.
        n_layer: number of transformer blocks.
        n_head: attention heads per block (must divide ``hidden_size``).
        max_timestep: size of the timestep embedding table; later steps share its last row.
        context_steps: the most steps T one training forward sees.
        token_layout: ``"single"``, the only layout (any other: ValueError saying how to retrain).
        dropout: dropout of embeddings and residual paths.
        attn_dropout: dropout of attention weights; 0 by default, as any other value takes
            PyTorch's CPU attention off its fused kernel.
        return_dropout: probability that training replaces a sequence's return embedding by
            the learned null return (classifier-free guidance).
        objective_dropout: probability that training masks each objective of a sequence on
            its own (STGG+-style), its return term replaced by a learned null vector, so one
            model conditions on any subset (a conditional prior; 0.5: all subsets alike).
        metadata: free-form JSON-serialisable dict stored in ``config.json``.
    """

    model_type = MODEL_TYPE

    def __init__(self, state_dim: int = 32, num_actions: int = 64, return_dim: int = 1,
                 hidden_size: int = 128, n_layer: int = 4, n_head: int = 4,
                 max_timestep: int = 256, context_steps: int = 64,
                 token_layout: str = TOKEN_LAYOUT, dropout: float = 0.1,
                 attn_dropout: float = 0.0, return_dropout: float = 0.0,
                 objective_dropout: float = 0.0, metadata: dict | None = None, **kwargs):
        if token_layout != TOKEN_LAYOUT:
            raise ValueError(f"token layout {token_layout!r} is an older molDT's (this one has "
                             f"the {TOKEN_LAYOUT!r} layout only); retrain the model with python "
                             "train.py --dataset DATASET --output_dir DIR")
        if hidden_size % n_head != 0:
            raise ValueError(f"hidden_size ({hidden_size}) must be divisible by n_head ({n_head})")
        for name, p in (("return_dropout", return_dropout), ("objective_dropout", objective_dropout)):
            if not 0.0 <= p < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {p}")
        self.state_dim, self.num_actions, self.return_dim = state_dim, num_actions, return_dim
        self.hidden_size, self.n_layer, self.n_head = hidden_size, n_layer, n_head
        self.max_timestep, self.context_steps = max_timestep, context_steps
        self.token_layout, self.dropout, self.attn_dropout = token_layout, dropout, attn_dropout
        self.return_dropout, self.objective_dropout = return_dropout, objective_dropout
        self.metadata = dict(metadata) if metadata else {}
        self.initializer_range = kwargs.pop("initializer_range", 0.02)
        self.model_version = kwargs.pop("model_version", MODEL_VERSION)
        super().__init__(**kwargs)


@dataclass
class DecisionTransformerOutput(ModelOutput):
    """Output of :class:`DecisionTransformerModel`: ``loss``, the mean cross-entropy over labels
    != -100 (None without labels), and ``logits`` [B, T, num_actions] for each step's action."""

    loss: torch.Tensor | None = None
    logits: torch.Tensor | None = None


# -- the rollout cache and the transformer block --------------------------------------------


class RolloutCache:
    """Preallocated keys and values of lockstep rollouts for :meth:`generation_step`.

    ``kv`` [layers, 2, rows, heads, capacity, head_dim] is allocated whole up front; rows
    ``:batch_size`` (twice that when ``paired``, for guidance: conditional rows, then their
    unconditional twins in the same order) and tokens ``:length`` are in use. Finished
    rollouts are dropped in place (:meth:`keep`, :meth:`select`), so they cost nothing further.

    ``weights`` (from ``new_cache``): each block's matmul weights copied as [in, out] contiguous
    matrices, which CPU BLAS multiplies faster at these sizes than an ``nn.Linear`` weight's
    transposed view. So a cache belongs to the weights it was made with: make a new one after
    a training step (rollouts always do).
    """

    def __init__(self, layers: int, batch_size: int, heads: int, head_dim: int, capacity: int,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu",
                 paired: bool = False, weights: list[BlockWeights] | None = None):
        rows = 2 * batch_size if paired else batch_size
        # empty, not zeros: only written slots (tokens :length) are ever read
        self.kv = torch.empty(layers, 2, rows, heads, capacity, head_dim, dtype=dtype, device=device)
        self.batch_size, self.capacity, self.paired, self.weights = batch_size, capacity, paired, weights
        self.length = 0

    @property
    def rows(self) -> int:
        """Rows in use: ``batch_size``, twice that when paired."""
        return 2 * self.batch_size if self.paired else self.batch_size

    def select(self, index: torch.LongTensor) -> RolloutCache:
        """Keep only the rollouts ``index``, in that order (both rows of each when paired)."""
        index = index.to(self.kv.device).long()
        if self.paired:
            index = torch.cat([index, index + self.batch_size])
        used = self.kv[:, :, :self.rows, :, :self.length]
        self.kv[:, :, :len(index), :, :self.length] = used.index_select(2, index)
        self.batch_size = len(index) // 2 if self.paired else len(index)
        return self

    def keep(self, mask: np.ndarray) -> np.ndarray:
        """Keep the rollouts where ``mask`` [batch_size] is True, in place; returns the new
        order (``order[j]``: the old position of the rollout now at j). Unpaired, only as many
        rows move as were dropped (kept rows from the end fill the holes), cheaper than
        :meth:`select` when a few of many finish; a paired cache keeps the order, so that
        row j and its twin stay ``batch_size`` apart.
        """
        if len(mask) != self.batch_size:
            raise ValueError(f"mask has {len(mask)} rows, the cache holds {self.batch_size}")
        if self.paired:
            order = np.flatnonzero(mask)
            self.select(torch.from_numpy(order))
            return order
        n = int(mask.sum())
        order = np.arange(n)
        holes = np.flatnonzero(~mask[:n])  # dropped rows among the first n positions
        if len(holes):
            movers = np.flatnonzero(mask[n:]) + n  # kept rows beyond them, as many as holes
            dst = torch.from_numpy(holes).to(self.kv.device)
            src = torch.from_numpy(movers).to(self.kv.device)
            self.kv[:, :, dst, :, :self.length] = self.kv[:, :, src, :, :self.length]
            order[holes] = movers
        self.batch_size = n
        return order


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, past: int,
           dropout: float = 0.0) -> torch.Tensor:
    """Causal attention of n new queries q [B, heads, n, d] over ``past`` cached plus n new keys
    (k, v [B, heads, past + n, d]): query i sees keys ``0..past + i``.
    Returns [B, heads, n, d]. A whole sequence (``past`` 0) goes through PyTorch's fused
    kernel; a few queries after a cache through two plain matmuls, faster on CPU for so few.
    """
    n = q.shape[2]
    if past == 0:
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout, is_causal=n > 1)
    w = (q @ k.transpose(2, 3)).mul_(q.shape[-1] ** -0.5)  # [B, heads, n, past + n]
    if n > 1:  # new token i sees the whole past and new tokens 0..i
        visible = torch.ones(n, past + n, dtype=torch.bool, device=q.device).tril(past)
        w = w.masked_fill_(~visible, float("-inf"))
    return w.softmax(-1) @ v


class BlockWeights(NamedTuple):
    """A block's matmul weights as [in, out] contiguous copies, for the cached step."""

    qkv: torch.Tensor  # [H, 3H]
    attn_proj: torch.Tensor  # [H, H]
    fc: torch.Tensor  # [H, 4H]
    mlp_proj: torch.Tensor  # [4H, H]


class Block(nn.Module):
    """A pre-LayerNorm transformer block: x + attn(ln_1(x)), then x + mlp(ln_2(x)). The forward
    calls functional ops on its own parameters: at one token per rollout per step, submodule
    dispatch would cost as much as a small model's arithmetic."""

    def __init__(self, hidden: int, heads: int, dropout: float, attn_dropout: float):
        super().__init__()
        self.heads = heads
        # in this order (the parameters' order, and the draws of a seeded initialisation)
        self.ln_1, self.qkv = nn.LayerNorm(hidden), nn.Linear(hidden, 3 * hidden)
        self.attn_proj, self.ln_2 = nn.Linear(hidden, hidden), nn.LayerNorm(hidden)
        self.fc, self.mlp_proj = nn.Linear(hidden, 4 * hidden), nn.Linear(4 * hidden, hidden)
        for proj in (self.attn_proj, self.mlp_proj):  # GPT-2 scales their initialisation
            proj.residual_projection = True
        self.dropout, self.attn_dropout = dropout, attn_dropout

    def transposed(self) -> BlockWeights:
        """Copies of the matmul weights as [in, out], contiguous (no autograd)."""
        with torch.no_grad():
            return BlockWeights(*(m.weight.t().contiguous() for m in
                                  (self.qkv, self.attn_proj, self.fc, self.mlp_proj)))

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None, past: int = 0,
                weights: BlockWeights | None = None) -> torch.Tensor:
        """x: [B, n, H] -> [B, n, H]. ``kv``: None (the n tokens are a whole causal sequence)
        or this layer's slice of a :class:`RolloutCache` [2, rows >= B, heads, capacity, d]
        holding ``past`` tokens, the new keys and values written after them. ``weights``:
        :meth:`transposed` copies to use instead of the parameters (inference only)."""
        b, n, h = x.shape
        heads, d = self.heads, h // self.heads
        drop = self.dropout if self.training else 0.0
        w = weights or BlockWeights(self.qkv.weight.t(), self.attn_proj.weight.t(),
                                    self.fc.weight.t(), self.mlp_proj.weight.t())
        x = x.reshape(b * n, h)  # 2-D matmuls (addmm) throughout: fewer kernels per token
        a = F.layer_norm(x, (h,), self.ln_1.weight, self.ln_1.bias, self.ln_1.eps)
        qkv = torch.addmm(self.qkv.bias, a, w.qkv)  # [B*n, 3H]
        q, k, v = qkv.view(b, n, 3, heads, d).permute(2, 0, 3, 1, 4)  # each [B, heads, n, d]
        if kv is not None:
            kv[0, :b, :, past:past + n] = k
            kv[1, :b, :, past:past + n] = v
            k, v = kv[0, :b, :, :past + n], kv[1, :b, :, :past + n]
        y = attend(q, k, v, past, self.attn_dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(b * n, h)
        x = self._residual(x, y, w.attn_proj, self.attn_proj.bias, drop)
        a = F.layer_norm(x, (h,), self.ln_2.weight, self.ln_2.bias, self.ln_2.eps)
        a = F.gelu(torch.addmm(self.fc.bias, a, w.fc), approximate="tanh")
        return self._residual(x, a, w.mlp_proj, self.mlp_proj.bias, drop).view(b, n, h)

    @staticmethod
    def _residual(x: torch.Tensor, y: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                  drop: float) -> torch.Tensor:
        """x + dropout(y @ weight + bias) (weight [in, out]); one fused addmm without dropout."""
        if drop > 0:
            return x + F.dropout(torch.addmm(bias, y, weight), drop, True)
        return torch.addmm(x, y, weight).add_(bias)


# -- the model ---------------------------------------------------------------------------------


class DecisionTransformerModel(PreTrainedModel):
    """Decision Transformer over (return-to-go, state, action) steps with a discrete action head."""

    config_class = DecisionTransformerConfig
    base_model_prefix = "moldt"
    main_input_name = "states"
    _no_split_modules = ["Block"]

    def __init__(self, config: DecisionTransformerConfig):
        super().__init__(config)
        h = config.hidden_size
        self.bos_action = config.num_actions  # also the id padded action inputs are mapped to
        if config.return_dim:
            self.embed_return = nn.Linear(config.return_dim, h)
        if config.return_dim and config.return_dropout > 0:
            # embed(R̂) of a dropped return (guidance's unconditional half); only with return
            # dropout, as it would learn nothing else and an unused parameter breaks DDP
            self.null_return = nn.Parameter(torch.zeros(h))
        if config.return_dim and config.objective_dropout > 0:
            # [K, H]: row k replaces objective k's term W[:, k] r_k of embed(R̂) when masked;
            # fine-tuning folds them into the bias (dt.train.prior), so only a prior has them
            self.null_objectives = nn.Parameter(torch.zeros(config.return_dim, h))
        # A plain Linear: ``embed_ln`` below normalises every token after the sum anyway.
        self.embed_state = nn.Linear(config.state_dim, h)
        self.embed_action = nn.Embedding(config.num_actions + 1, h)
        self.embed_timestep = nn.Embedding(config.max_timestep, h)
        self.embed_ln = nn.LayerNorm(h)
        self.blocks = nn.ModuleList(Block(h, config.n_head, config.dropout, config.attn_dropout)
                                    for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(h)
        self.action_head = nn.Linear(h, config.num_actions)
        self.post_init()

    def _init_weights(self, module: nn.Module) -> None:
        """GPT-2's: N(0, 0.02) weights, zero biases, residual projections scaled by
        1/sqrt(2 n_layer), LayerNorms at identity, null vectors 0."""
        std = self.config.initializer_range
        if isinstance(module, nn.Linear):
            if getattr(module, "residual_projection", False):
                std = std / math.sqrt(2 * self.config.n_layer)
            nn.init.normal_(module.weight, 0.0, std)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, 0.0, std)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
        elif isinstance(module, DecisionTransformerModel):
            if module.has_null_return:
                nn.init.zeros_(module.null_return)
            if module.has_null_objectives:
                nn.init.zeros_(module.null_objectives)

    @property
    def has_null_return(self) -> bool:
        """Whether the model can drop its return (trained with ``return_dropout`` > 0)."""
        return hasattr(self, "null_return")

    @property
    def has_null_objectives(self) -> bool:
        """Whether it can mask single objectives (trained with ``objective_dropout`` > 0)."""
        return hasattr(self, "null_objectives")

    # -- embeddings --------------------------------------------------------------------------

    def _time(self, timesteps: torch.Tensor) -> torch.Tensor:
        return self.embed_timestep(timesteps.long().clamp(0, self.config.max_timestep - 1))

    def _action_inputs(self, actions: torch.Tensor, attention_mask: torch.Tensor | None):
        """Map padded (mask 0) or negative (e.g. -100) action inputs to the BOS/pad id."""
        invalid = actions < 0
        if attention_mask is not None:
            invalid = invalid | (attention_mask == 0)
        return actions.masked_fill(invalid, self.bos_action)

    def _returns(self, returns_to_go: torch.Tensor | None, drop: torch.Tensor | None,
                 mask: torch.Tensor | None = None) -> torch.Tensor | float:
        """embed(R̂) [B, ..., H]: the null return on rows where ``drop`` [B], objective k's null
        vector for its term where ``mask`` [B, K]; 0 for a return-free model."""
        if not self.config.return_dim:
            return 0.0
        rtg = returns_to_go.to(self.dtype)
        if mask is not None and not self.has_null_objectives:
            raise ValueError("this model cannot mask objectives: train it with --objective_dropout > 0")
        if self.has_null_objectives:  # always in the graph, as the null return below
            if mask is None:
                mask = torch.zeros(rtg.shape[0], rtg.shape[-1], dtype=torch.bool, device=rtg.device)
            middle = (1,) * (rtg.dim() - 2)  # the time axis, if any
            keep = (~mask).to(rtg.dtype).view(mask.shape[0], *middle, -1)  # [B, (1,) K]
            nulls = mask.to(rtg.dtype) @ self.null_objectives.to(rtg.dtype)  # [B, H]
            r = self.embed_return(rtg * keep) + nulls.view(nulls.shape[0], *middle, -1)
        else:
            r = self.embed_return(rtg)
        if drop is not None and not self.has_null_return:
            raise ValueError("this model has no null return: train it with --return_dropout > 0 "
                             "to drop returns or use guidance")
        if self.has_null_return:  # always in the graph, so that the parameter always has a grad
            if drop is None:
                drop = torch.zeros(r.shape[0], dtype=torch.bool, device=r.device)
            shape = (-1,) + (1,) * (r.dim() - 1)
            r = torch.where(drop.view(shape), self.null_return.to(r.dtype), r)
        return r

    def _embed(self, returns_to_go, states, actions, timesteps, attention_mask, drop, mask=None):
        """Token embeddings [B, T, H], one a step."""
        time = self._time(timesteps)  # [B, T, H]
        r = self._returns(returns_to_go, drop, mask) + time
        s = self.embed_state(states.to(self.dtype)) + time
        actions = self._action_inputs(actions, attention_mask)
        bos = actions.new_full((actions.shape[0], 1), self.bos_action)
        prev = torch.cat([bos, actions[:, :-1]], dim=1)  # a_{t-1}, BOS at the window start
        return self.embed_ln(r + s + self.embed_action(prev))

    def _transformer(self, x: torch.Tensor, cache: RolloutCache | None = None) -> torch.Tensor:
        """Tokens [B, n, H] through dropout, the blocks and ``ln_f``; with a cache, after its
        ``length`` tokens (it grows by n)."""
        x = F.dropout(x, self.config.dropout, self.training)
        if cache is None:
            for block in self.blocks:
                x = block(x)
        else:
            past, n = cache.length, x.shape[1]
            if x.shape[0] != cache.rows:
                raise ValueError(f"{x.shape[0]} new rows but the cache holds {cache.rows}")
            if past + n > cache.capacity:
                raise ValueError(f"cache full: {past} + {n} tokens > capacity {cache.capacity}")
            # .forward, not the module call: nn.Module's hook dispatch is dear at one token
            weights = cache.weights or [None] * len(self.blocks)
            for layer, block in enumerate(self.blocks):
                x = block.forward(x, cache.kv[layer], past, weights[layer])
            cache.length = past + n
        return F.layer_norm(x, x.shape[-1:], self.ln_f.weight, self.ln_f.bias, self.ln_f.eps)

    # -- training / scoring ------------------------------------------------------------------

    def forward(self, returns_to_go: torch.Tensor | None, states: torch.Tensor,
                actions: torch.Tensor, timesteps: torch.Tensor,
                attention_mask: torch.Tensor | None = None, labels: torch.Tensor | None = None,
                drop_returns: torch.Tensor | None = None,
                mask_objectives: torch.Tensor | None = None, return_dict: bool = True,
                num_items_in_batch: int | torch.Tensor | None = None,
                **kwargs) -> DecisionTransformerOutput | tuple:
        """Score T steps at once.

        Args:
            returns_to_go: [B, T, R] float (may be None when R is 0).
            states: [B, T, D] float.
            actions: [B, T] long, the action taken at each step.
            timesteps: [B, T] long, 0-based step index (clamped to ``max_timestep - 1``).
            attention_mask: [B, T], 1 for a real step, 0 for padding, which must be on the
                right (causal attention then never lets a real step see it).
            labels: [B, T] long, -100 where ignored.
            drop_returns: [B] bool, rows given the null return; in training with
                ``return_dropout`` p > 0 and none given, each row with probability p.
            mask_objectives: [B, K] bool, objectives given their null vectors; in training
                with ``objective_dropout`` q > 0 and none given, each with probability q.
            num_items_in_batch: set by ``Trainer``: the non-ignored labels over all
                gradient-accumulation micro-batches; the loss is then the summed
                cross-entropy over it, so accumulation gives one large batch's gradient.

        Returns :class:`DecisionTransformerOutput` (logits [B, T, num_actions]), or
        ``(loss, logits)`` without a None loss if ``return_dict`` is False.
        """
        b = actions.shape[0]
        if drop_returns is None and self.training and self.has_null_return:
            drop_returns = torch.rand(b, device=states.device) < self.config.return_dropout
        if mask_objectives is None and self.training and self.has_null_objectives:
            mask_objectives = (torch.rand(b, self.config.return_dim, device=states.device)
                               < self.config.objective_dropout)
        tokens = self._embed(returns_to_go, states, actions, timesteps, attention_mask,
                             drop_returns, mask_objectives)
        logits = self.action_head(self._transformer(tokens))  # [B, T, A]: token t predicts a_t
        loss = None
        if labels is not None:
            loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(),
                                   labels.reshape(-1).long(), ignore_index=IGNORE_INDEX,
                                   reduction="mean" if num_items_in_batch is None else "sum")
            if num_items_in_batch is not None:
                loss = loss / num_items_in_batch
        output = DecisionTransformerOutput(loss=loss, logits=logits)
        return output if return_dict else output.to_tuple()

    # -- closed-loop generation --------------------------------------------------------------

    @torch.no_grad()
    def generation_step(self, returns_to_go: torch.Tensor | None, states: torch.Tensor,
                        prev_actions: torch.Tensor | None, timesteps: torch.Tensor,
                        cache: RolloutCache, guidance: float | None = None) -> torch.Tensor:
        """Advance B lockstep rollouts one step: logits [B, num_actions] for a_t, with only
        step t's new token through the transformer.

        Args:
            returns_to_go: [B, R] float, R̂_t (None for a return-free model).
            states: [B, D] float, s_t.
            prev_actions: [B] long, a_{t-1}; None at t == 0.
            timesteps: [B] long, t.
            cache: a :meth:`new_cache` (empty at t == 0), advanced in place.
            guidance: classifier-free guidance weight w (a cache made with ``guidance=True``):
                uncond + w (cond − uncond), the unconditional rows with the null return;
                w = 1 is the conditional policy, w = 0 the unconditional one.
        """
        if (prev_actions is None) != (cache.length == 0):
            raise ValueError("prev_actions must be None exactly when the cache is empty "
                             "(t == 0); start each rollout with a new_cache()")
        if (guidance is not None) != cache.paired:
            raise ValueError("guidance needs a cache made with new_cache(..., guidance=True), "
                             "and such a cache needs guidance")
        b = states.shape[0]
        time = self._time(timesteps)  # [B, H]
        s = self.embed_state(states.to(self.dtype)) + time
        if guidance is not None:  # two rows per rollout: conditional, then unconditional
            r = self._returns(torch.cat([returns_to_go, returns_to_go]),
                              torch.arange(2 * b, device=states.device) >= b)
            s, time = torch.cat([s, s]), torch.cat([time, time])
            if prev_actions is not None:
                prev_actions = torch.cat([prev_actions, prev_actions])
        else:
            r = self._returns(returns_to_go, None)
        r = r + time
        if prev_actions is None:
            prev_actions = torch.full((s.shape[0],), self.bos_action, device=states.device)
        tokens = (r + s + self.embed_action(prev_actions.long()))[:, None]  # [B', 1, H]
        hidden = self._transformer(self.embed_ln(tokens), cache)
        logits = self.action_head(hidden[:, -1])  # [B', A]
        if guidance is None:
            return logits
        return logits[b:] + guidance * (logits[:b] - logits[b:])  # uncond + w (cond - uncond)

    def new_cache(self, batch_size: int, max_steps: int, guidance: bool = False) -> RolloutCache:
        """An empty preallocated key/value cache for ``batch_size`` rollouts of at most
        ``max_steps`` steps (two rows each with ``guidance``), for :meth:`generation_step`."""
        if self.training:
            raise ValueError("the rollout cache is for inference: call model.eval() first")
        if guidance and not self.has_null_return:
            raise ValueError("guidance needs a model trained with --return_dropout > 0")
        cfg = self.config
        return RolloutCache(cfg.n_layer, batch_size, cfg.n_head, cfg.hidden_size // cfg.n_head,
                            max_steps, self.dtype, self.device,
                            paired=guidance, weights=[b.transposed() for b in self.blocks])
