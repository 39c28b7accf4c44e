"""The Decision Transformer: return-to-go, state and action tokens through a GPT-2 backbone.

The model knows nothing about chemistry. It sees float return vectors ``R̂_t`` [R], float state
vectors ``s_t`` [D] and integer action ids ``a_t`` in ``0..num_actions-1``, and predicts a
distribution over the next action. Two token layouts are supported:

- ``"triple"``: three tokens per step, ``(R̂_1, s_1, a_1, R̂_2, s_2, a_2, ...)``, as in the
  original Decision Transformer; ``a_t`` is predicted from the ``s_t`` token.
- ``"single"``: one token per step, ``embed(R̂_t) + embed(s_t) + embed(a_{t-1})`` with
  ``a_0`` a learned BOS id (``num_actions``); ``a_t`` is predicted from token ``t``. The
  sequence is a third as long, so attention is about nine times cheaper.

Time is carried only by a learned timestep embedding added to every token of a step. GPT-2's
own position embedding (``wpe``) is replaced by a parameter-free zero: a training window starts at
an arbitrary step of a trajectory, so "token 0 of the window" means nothing, while the timestep
does. Without it the same step gets the same embedding in a training window and in a long cached
rollout.

A checkpoint directory (``save_pretrained``) holds ``config.json`` (with the free-form
``metadata`` dict the training code fills: grammar vocabulary, objectives, return scaling) and
``model.safetensors``; :func:`load_model` is the one way to read it back.
"""

from __future__ import annotations

import inspect
import json
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import GPT2Config, GPT2Model, PretrainedConfig, PreTrainedModel
from transformers.utils import ModelOutput

MODEL_TYPE = "moldt_decision_transformer"
TOKEN_LAYOUTS = ("triple", "single")
IGNORE_INDEX = -100

# transformers 5.x renamed GPT2Model's ``past_key_values=`` to ``cache=`` (the old name warns and
# goes in 5.40); 4.x only knows the old name. Use whichever this install's GPT2Model declares.
_BACKBONE_CACHE_KWARG = (
    "cache" if "cache" in inspect.signature(GPT2Model.forward).parameters else "past_key_values"
)


class DecisionTransformerConfig(PretrainedConfig):
    """Configuration of :class:`DecisionTransformerModel`.

    Args:
        state_dim: size D of a state feature vector.
        num_actions: size of the action vocabulary (ids ``0..num_actions-1``; STOP is one of them).
        return_dim: size R of a return-to-go vector (one entry per objective).
        hidden_size: width H of every token embedding and of the backbone.
        n_layer: number of transformer blocks.
        n_head: attention heads per block (must divide ``hidden_size``).
        max_timestep: size of the timestep embedding table; larger timesteps are clamped to
            ``max_timestep - 1`` (steps past it share the last embedding).
        context_steps: the most steps T one training forward sees.
        token_layout: ``"triple"`` (3 tokens per step) or ``"single"`` (1 token per step).
        dropout: dropout of embeddings and residual paths.
        attn_dropout: dropout of attention weights. 0 by default: any other value pushes
            PyTorch's CPU attention off its fused kernel (about 1.35x slower training here).
        metadata: free-form JSON-serialisable dict stored in ``config.json``.
    """

    model_type = MODEL_TYPE

    def __init__(
        self,
        state_dim: int = 32,
        num_actions: int = 64,
        return_dim: int = 1,
        hidden_size: int = 128,
        n_layer: int = 4,
        n_head: int = 4,
        max_timestep: int = 256,
        context_steps: int = 64,
        token_layout: str = "triple",
        dropout: float = 0.1,
        attn_dropout: float = 0.0,
        metadata: dict | None = None,
        **kwargs,
    ):
        if token_layout not in TOKEN_LAYOUTS:
            raise ValueError(f"token_layout must be one of {TOKEN_LAYOUTS}, got {token_layout!r}")
        if hidden_size % n_head != 0:
            raise ValueError(f"hidden_size ({hidden_size}) must be divisible by n_head ({n_head})")
        self.state_dim = state_dim
        self.num_actions = num_actions
        self.return_dim = return_dim
        self.hidden_size = hidden_size
        self.n_layer = n_layer
        self.n_head = n_head
        self.max_timestep = max_timestep
        self.context_steps = context_steps
        self.token_layout = token_layout
        self.dropout = dropout
        self.attn_dropout = attn_dropout
        self.metadata = dict(metadata) if metadata else {}
        self.initializer_range = kwargs.pop("initializer_range", 0.02)
        super().__init__(**kwargs)

    @property
    def tokens_per_step(self) -> int:
        return 3 if self.token_layout == "triple" else 1

    @property
    def n_positions(self) -> int:
        """Backbone sequence capacity: a full training window or a ``max_timestep``-step rollout.

        Nominal in transformers 5.x (the position embedding is a zero with no table, masks are
        built on the fly); kept so that GPT2Config stays truthful.
        """
        return self.tokens_per_step * max(self.context_steps, self.max_timestep)


@dataclass
class DecisionTransformerOutput(ModelOutput):
    """Output of :class:`DecisionTransformerModel`.

    loss: mean cross-entropy over labels != -100 (None without labels).
    logits: [B, T, num_actions] scores for the action of each step.
    past_key_values: the backbone's key/value cache (``use_cache=True`` only).
    """

    loss: torch.Tensor | None = None
    logits: torch.Tensor | None = None
    past_key_values: object | None = None


class _ZeroPositionEmbedding(nn.Module):
    """Stands in for GPT-2's ``wpe``: a position embedding that is always zero.

    Training windows start at arbitrary steps of a trajectory, so a token's place in the window
    means nothing; the timestep embedding is the position. Having no parameter (rather than a
    zeroed, frozen table) means no optimizer, weight decay or checkpoint load can make it
    non-zero, and it takes no room in ``model.safetensors``.
    """

    def forward(self, position_ids: torch.Tensor) -> torch.Tensor:
        # [..., L, 1] integer zeros: they broadcast over H and adding them keeps the dtype of
        # inputs_embeds. No buffer, as from_pretrained leaves non-persistent buffers uninitialised.
        return position_ids.new_zeros(*position_ids.shape, 1)


class _NoTokenEmbedding(nn.Module):
    """Stands in for GPT-2's ``wte``: the backbone only ever gets ``inputs_embeds``.

    A real (unused) table would be a parameter without a gradient, which distributed data
    parallel training reports as an error unless told to search for unused parameters.
    """

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        raise TypeError("the Decision Transformer backbone takes inputs_embeds, not input_ids")


class DecisionTransformerModel(PreTrainedModel):
    """Decision Transformer over (return-to-go, state, action) steps with a discrete action head."""

    config_class = DecisionTransformerConfig
    base_model_prefix = "moldt"
    main_input_name = "states"

    def __init__(self, config: DecisionTransformerConfig):
        super().__init__(config)
        h = config.hidden_size
        self.bos_action = config.num_actions  # also the id padded action inputs are mapped to
        self.embed_return = nn.Linear(config.return_dim, h)
        # A plain Linear: ``embed_ln`` below normalises every token after the sum anyway.
        self.embed_state = nn.Linear(config.state_dim, h)
        self.embed_action = nn.Embedding(config.num_actions + 1, h)
        self.embed_timestep = nn.Embedding(config.max_timestep, h)
        self.embed_ln = nn.LayerNorm(h)
        backbone_config = GPT2Config(
            vocab_size=1,  # wte is replaced below: the backbone is fed inputs_embeds
            n_positions=config.n_positions,
            n_embd=h,
            n_layer=config.n_layer,
            n_head=config.n_head,
            resid_pdrop=config.dropout,
            embd_pdrop=config.dropout,
            attn_pdrop=config.attn_dropout,
            # The same tanh-approximated GELU as GPT-2's "gelu_new", as one fused kernel.
            activation_function="gelu_pytorch_tanh",
            initializer_range=config.initializer_range,
            use_cache=False,
            bos_token_id=None,
            eos_token_id=None,
        )
        self.backbone = GPT2Model(backbone_config)
        self.backbone.wte = _NoTokenEmbedding()
        self.backbone.wpe = _ZeroPositionEmbedding()
        self.action_head = nn.Linear(h, config.num_actions)
        self.post_init()

    # -- embeddings --------------------------------------------------------------------------

    def _time(self, timesteps: torch.Tensor) -> torch.Tensor:
        return self.embed_timestep(timesteps.long().clamp(0, self.config.max_timestep - 1))

    def _action_inputs(self, actions: torch.Tensor, attention_mask: torch.Tensor | None):
        """Map padded (mask 0) or negative (e.g. -100) action inputs to the BOS/pad id."""
        invalid = actions < 0
        if attention_mask is not None:
            invalid = invalid | (attention_mask == 0)
        return actions.masked_fill(invalid, self.bos_action)

    def _embed(self, returns_to_go, states, actions, timesteps, attention_mask):
        """Token embeddings [B, tokens_per_step * T, H] and their mask (or None)."""
        b, t = actions.shape
        time = self._time(timesteps)  # [B, T, H]
        r = self.embed_return(returns_to_go.to(self.dtype)) + time
        s = self.embed_state(states.to(self.dtype)) + time
        actions = self._action_inputs(actions, attention_mask)
        if self.config.token_layout == "single":
            bos = actions.new_full((b, 1), self.bos_action)
            prev = torch.cat([bos, actions[:, :-1]], dim=1)  # a_{t-1}, BOS at the window start
            tokens = r + s + self.embed_action(prev)
            mask = attention_mask
        else:
            a = self.embed_action(actions) + time
            # (R̂_1, s_1, a_1, R̂_2, s_2, a_2, ...): [B, T, 3, H] -> [B, 3T, H]
            tokens = torch.stack([r, s, a], dim=2).reshape(b, 3 * t, -1)
            mask = None if attention_mask is None else attention_mask.repeat_interleave(3, dim=1)
        return self.embed_ln(tokens), mask

    def _backbone(self, tokens, attention_mask, past_key_values, use_cache):
        out = self.backbone(
            inputs_embeds=tokens,
            attention_mask=attention_mask,
            use_cache=use_cache,
            **{_BACKBONE_CACHE_KWARG: past_key_values},
        )
        cache = getattr(out, _BACKBONE_CACHE_KWARG) if use_cache else None
        return out.last_hidden_state, cache

    # -- training / scoring ------------------------------------------------------------------

    def forward(
        self,
        returns_to_go: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        past_key_values=None,
        use_cache: bool = False,
        return_dict: bool = True,
        num_items_in_batch: int | torch.Tensor | None = None,
        **kwargs,
    ) -> DecisionTransformerOutput | tuple:
        """Score T steps at once.

        Args:
            returns_to_go: [B, T, R] float.
            states: [B, T, D] float.
            actions: [B, T] long, the action taken at each step (an input token).
            timesteps: [B, T] long, 0-based step index (clamped to ``max_timestep - 1``).
            attention_mask: [B, T], 1 for a real step and 0 for padding (right padding).
                With ``past_key_values`` it covers the new steps only.
            labels: [B, T] long, -100 where ignored.
            past_key_values: a cache from an earlier call; the new steps follow it (single
                layout: the first new step's a_{t-1} is BOS, so closed-loop rollouts should use
                :meth:`generation_step`).
            use_cache: return the key/value cache.
            num_items_in_batch: set by ``Trainer`` (because ``forward`` takes ``**kwargs``): the
                number of non-ignored labels over all gradient-accumulation micro-batches. The
                loss is then the summed cross-entropy divided by it, so accumulation gives the
                same gradient as one large batch.

        Returns:
            :class:`DecisionTransformerOutput` with logits [B, T, num_actions], or a tuple
            ``(loss, logits, past_key_values)`` without the None entries if ``return_dict`` is
            False. Other ``kwargs`` are ignored.
        """
        b, t = actions.shape
        tokens, mask = self._embed(returns_to_go, states, actions, timesteps, attention_mask)
        if mask is not None and past_key_values is not None:
            past = past_key_values.get_seq_length()
            mask = torch.cat([mask.new_ones(b, past), mask], dim=1)
        hidden, cache = self._backbone(tokens, mask, past_key_values, use_cache)
        if self.config.token_layout == "triple":
            hidden = hidden.reshape(b, t, 3, -1)[:, :, 1]  # the s_t tokens predict a_t
        logits = self.action_head(hidden)  # [B, T, num_actions]

        loss = None
        if labels is not None:
            loss = F.cross_entropy(
                logits.reshape(-1, logits.shape[-1]).float(),
                labels.reshape(-1).long(),
                ignore_index=IGNORE_INDEX,
                reduction="mean" if num_items_in_batch is None else "sum",
            )
            if num_items_in_batch is not None:
                loss = loss / num_items_in_batch
        output = DecisionTransformerOutput(loss=loss, logits=logits, past_key_values=cache)
        return output if return_dict else output.to_tuple()

    # -- closed-loop generation --------------------------------------------------------------

    @torch.no_grad()
    def generation_step(
        self,
        returns_to_go: torch.Tensor,
        states: torch.Tensor,
        prev_actions: torch.Tensor | None,
        timesteps: torch.Tensor,
        past_key_values=None,
    ):
        """Advance B lockstep rollouts by one step and score the action of that step.

        Args:
            returns_to_go: [B, R] float, R̂_t.
            states: [B, D] float, s_t.
            prev_actions: [B] long, a_{t-1}; None at t == 0.
            timesteps: [B] long, t.
            past_key_values: at t == 0 an empty :meth:`new_cache` (the fast path rollouts
                use) or None (a transformers ``DynamicCache`` is made); after that, the cache
                returned by the previous step.

        Returns:
            ``(logits [B, num_actions] for a_t, cache)``. Only the new tokens (triple layout:
            ``a_{t-1}`` when t > 0, then ``R̂_t, s_t``; single layout: the one token of step t)
            go through the backbone.
        """
        if isinstance(past_key_values, RolloutCache) and (
                (prev_actions is None) != (past_key_values.length == 0)):
            raise ValueError("prev_actions must be None exactly when the cache is empty "
                             "(t == 0); start each rollout with a new_cache()")
        b = states.shape[0]
        time = self._time(timesteps)  # [B, H]
        r = self.embed_return(returns_to_go.to(self.dtype)) + time
        s = self.embed_state(states.to(self.dtype)) + time
        if self.config.token_layout == "single":
            if prev_actions is None:
                prev_actions = torch.full((b,), self.bos_action, device=states.device)
            tokens = (r + s + self.embed_action(prev_actions.long()))[:, None]  # [B, 1, H]
        else:
            parts = [r, s]
            if prev_actions is not None:
                a = self.embed_action(prev_actions.long()) + self._time(timesteps.long() - 1)
                parts.insert(0, a)
            tokens = torch.stack(parts, dim=1)  # [B, 2 or 3, H]
        if isinstance(past_key_values, RolloutCache):
            hidden = self._rollout_backbone(self.embed_ln(tokens), past_key_values)
            return self.action_head(hidden[:, -1]), past_key_values
        hidden, cache = self._backbone(self.embed_ln(tokens), None, past_key_values, True)
        return self.action_head(hidden[:, -1]), cache

    def new_cache(self, batch_size: int, max_steps: int) -> RolloutCache:
        """An empty preallocated key/value cache for ``batch_size`` rollouts of at most
        ``max_steps`` steps, to pass to :meth:`generation_step` as ``past_key_values``."""
        cfg, gpt2 = self.config, self.backbone.config
        # _rollout_backbone re-implements GPT2Block for inference: hold it to the settings it
        # assumes rather than silently diverge from the training-time forward.
        if self.training:
            raise ValueError("the rollout cache is for inference: call model.eval() first")
        if (gpt2.activation_function != "gelu_pytorch_tanh" or gpt2.scale_attn_by_inverse_layer_idx
                or gpt2.reorder_and_upcast_attn or not gpt2.scale_attn_weights):
            raise ValueError("the rollout cache supports only this model's own GPT-2 settings")
        return RolloutCache(cfg.n_layer, batch_size, cfg.n_head, cfg.hidden_size // cfg.n_head,
                           cfg.tokens_per_step * max_steps, self.dtype, self.device)

    def _rollout_backbone(self, x: torch.Tensor, cache: RolloutCache) -> torch.Tensor:
        """The GPT-2 backbone over new tokens ``x`` [B, n, H] that follow ``cache``.

        ``GPT2Model``'s eval-mode arithmetic (pre-LayerNorm blocks, attention scaled by
        1/sqrt(head_dim), final ``ln_f``; equal to it within ~1e-7, the additions being
        ordered differently) from its own parameters, but keys and values are written into
        preallocated buffers: no per-step mask construction, cache concatenation or cache
        bookkeeping, which dominate a one-token step of a small model. Dropout is not
        applied (``new_cache`` refuses a model in training mode).
        """
        b, n, h = x.shape
        past = cache.length
        if b != cache.batch_size:
            raise ValueError(f"{b} new rows but the cache holds {cache.batch_size}")
        if past + n > cache.capacity:
            raise ValueError(f"cache full: {past} + {n} tokens > capacity {cache.capacity}")
        heads, dim = cache.heads, cache.head_dim
        scale = dim ** -0.5
        mask = None
        if n > 1:  # new token i sees the whole past and new tokens 0..i: [n, past + n]
            mask = torch.ones(n, past + n, dtype=torch.bool, device=x.device).tril(past)
        x = x.reshape(b * n, h)
        # Functional calls on the modules' own parameters: the same kernels as GPT2Block, without
        # nn.Module dispatch, which costs as much as the arithmetic at one token per rollout.
        for layer, block in enumerate(self.backbone.h):
            attn, mlp = block.attn, block.mlp
            a = F.layer_norm(x, (h,), block.ln_1.weight, block.ln_1.bias, block.ln_1.eps)
            q, k, v = torch.addmm(attn.c_attn.bias, a, attn.c_attn.weight).split(h, dim=1)
            keys, values = cache.kv[layer, 0, :b], cache.kv[layer, 1, :b]  # [B, heads, T, d]
            keys[:, :, past:past + n] = k.view(b, n, heads, dim).transpose(1, 2)
            values[:, :, past:past + n] = v.view(b, n, heads, dim).transpose(1, 2)
            # Plain matmul attention: for a few query tokens it is faster on CPU than SDPA's
            # flash kernel and equal to it within 1e-6.
            w = q.view(b, n, heads, dim).transpose(1, 2) @ keys[:, :, :past + n].transpose(2, 3)
            w = w.mul_(scale)  # [B, heads, n, past + n]
            if mask is not None:
                w = w.masked_fill_(~mask, float("-inf"))
            y = w.softmax(-1) @ values[:, :, :past + n]  # [B, heads, n, d]
            x = torch.addmm(x, y.transpose(1, 2).reshape(b * n, h), attn.c_proj.weight).add_(
                attn.c_proj.bias)
            a = F.layer_norm(x, (h,), block.ln_2.weight, block.ln_2.bias, block.ln_2.eps)
            a = F.gelu(torch.addmm(mlp.c_fc.bias, a, mlp.c_fc.weight), approximate="tanh")
            x = torch.addmm(x, a, mlp.c_proj.weight).add_(mlp.c_proj.bias)
        cache.length = past + n
        return self.backbone.ln_f(x).view(b, n, h)


class RolloutCache:
    """Preallocated keys and values of lockstep rollouts for :meth:`generation_step`.

    ``kv`` is [layers, 2, batch, heads, capacity, head_dim], allocated whole up front
    (float32, 4 layers of width 128, batch 256, 61 steps: 64 MB, three times that in the
    triple layout); rows ``:batch_size`` and tokens ``:length`` are in use. Finished rows are
    dropped in place, copying only the tokens written so far, so they cost nothing further:
    :meth:`keep` (what rollouts use) moves only as many rows as were dropped and reorders the
    rest; :meth:`select` keeps a given order (``select_cache``'s contract, as for
    transformers' caches).
    """

    def __init__(self, layers: int, batch_size: int, heads: int, head_dim: int, capacity: int,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"):
        # empty, not zeros: only written slots (tokens :length) are ever read
        self.kv = torch.empty(layers, 2, batch_size, heads, capacity, head_dim, dtype=dtype,
                              device=device)
        self.batch_size, self.heads, self.head_dim = batch_size, heads, head_dim
        self.capacity = capacity
        self.length = 0

    def get_seq_length(self) -> int:
        return self.length

    def select(self, index: torch.LongTensor) -> RolloutCache:
        """Keep only the rows ``index`` (in that order), in place; returns self."""
        index = index.to(self.kv.device)
        used = self.kv[:, :, :self.batch_size, :, :self.length]
        self.kv[:, :, :len(index), :, :self.length] = used.index_select(2, index)
        self.batch_size = len(index)
        return self

    def keep(self, mask: np.ndarray) -> np.ndarray:
        """Keep the rows where ``mask`` [batch_size] (bool) is True, in place, moving only as
        many rows as were dropped: the last kept rows fill the holes the dropped ones leave
        among the first ``mask.sum()``. Returns the new order: ``order[j]`` is the old
        position of the row now at position j (apply it to whatever is indexed like the
        rows). Cheaper than :meth:`select`, which copies every kept row, when a few of
        many rows finish."""
        if len(mask) != self.batch_size:
            raise ValueError(f"mask has {len(mask)} rows, the cache holds {self.batch_size}")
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


def select_cache(past_key_values, index: torch.LongTensor):
    """Keep only the batch rows ``index`` of a cache (e.g. drop finished rollouts).

    A :class:`RolloutCache` or a transformers ``Cache`` (``DynamicCache``) is changed in place
    and returned; a legacy tuple of per-layer ``(key, value)`` tensors [B, heads, tokens,
    head_dim] gives a new tuple.
    """
    if past_key_values is None:
        return None
    if isinstance(past_key_values, RolloutCache):
        return past_key_values.select(index)
    if hasattr(past_key_values, "batch_select_indices"):
        past_key_values.batch_select_indices(index)
        return past_key_values
    return tuple(tuple(t[index.to(t.device)] for t in layer) for layer in past_key_values)


def load_model(path: str, device: str | torch.device = "cpu") -> DecisionTransformerModel:
    """Load a molDT checkpoint directory (config.json + model.safetensors) in eval mode.

    Raises ValueError with a one-line message when the directory is missing, lacks either
    file, or holds a checkpoint of another model type.
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise ValueError(f"model directory not found: {path}")
    config_path = os.path.join(path, "config.json")
    if not os.path.isfile(config_path):
        raise ValueError(f"not a molDT checkpoint: {path} has no config.json")
    try:
        with open(config_path, encoding="utf-8") as f:
            model_type = json.load(f).get("model_type")
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(f"unreadable config.json in {path}: {err}") from None
    if model_type != MODEL_TYPE:
        raise ValueError(
            f"not a molDT checkpoint: {path} has model_type {model_type!r}, expected {MODEL_TYPE!r}"
        )
    if not os.path.isfile(os.path.join(path, "model.safetensors")):
        raise ValueError(f"not a molDT checkpoint: {path} has no model.safetensors")
    model = DecisionTransformerModel.from_pretrained(path, use_safetensors=True)
    return model.to(device).eval()
