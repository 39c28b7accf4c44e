"""The seeded synthetic batch and the models that ``bench/train.py`` times: Hugging Face's
Decision Transformer and molDT's, at the same size, each with its
optimizer (:class:`Trainer`, one forward + backward + step per call)."""

from __future__ import annotations

from contextlib import nullcontext

import torch
import torch.nn.functional as F
import transformers

from dt.model import DecisionTransformerConfig, DecisionTransformerModel

STEPS = 50  # steps per trajectory
STATE_DIM = 32
NUM_ACTIONS = 64
RETURN_DIM = 1
HIDDEN = 128
LAYERS = 4
HEADS = 4
DROPOUT = 0.1
MAX_TIMESTEP = 256
LR = 1e-4
MODELS = ("hf", "single")
TOKENS_PER_STEP = {"hf": 3, "single": 1, "single-compile": 1}


def make_data(batch: int, seed: int, device: torch.device) -> dict:
    """One seeded synthetic batch, shared by every model."""
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, NUM_ACTIONS, (batch, STEPS), generator=g)
    data = {
        "returns_to_go": torch.rand(batch, STEPS, RETURN_DIM, generator=g),
        "states": torch.randn(batch, STEPS, STATE_DIM, generator=g),
        "actions": actions,
        "actions_onehot": F.one_hot(actions, NUM_ACTIONS).float(),
        "timesteps": torch.arange(STEPS).expand(batch, STEPS).contiguous(),
        "attention_mask": torch.ones(batch, STEPS, dtype=torch.long),
        "labels": actions.clone(),
    }
    return {k: v.to(device) for k, v in data.items()}


def make_model(name: str, args) -> torch.nn.Module:
    torch.manual_seed(args.seed)
    if name == "hf":
        act = {"match": "gelu_new", "default": "relu"}[args.hf_activation]
        config = transformers.DecisionTransformerConfig(
            state_dim=STATE_DIM, act_dim=NUM_ACTIONS, hidden_size=HIDDEN, n_layer=LAYERS,
            n_head=HEADS, max_ep_len=MAX_TIMESTEP, n_positions=3 * STEPS, action_tanh=False,
            activation_function=act, resid_pdrop=DROPOUT, embd_pdrop=DROPOUT,
            attn_pdrop=DROPOUT, use_cache=False, bos_token_id=None, eos_token_id=None,
        )
        model = transformers.DecisionTransformerModel(config)
    else:
        # Ours at its defaults (one token a step; attention dropout 0, which keeps the fused
        # attention kernel)
        config = DecisionTransformerConfig(
            state_dim=STATE_DIM, num_actions=NUM_ACTIONS, return_dim=RETURN_DIM,
            hidden_size=HIDDEN, n_layer=LAYERS, n_head=HEADS, max_timestep=MAX_TIMESTEP,
            context_steps=STEPS, dropout=DROPOUT,
        )
        model = DecisionTransformerModel(config)
    return model.to(args.device).train()


class Trainer:
    """One model, its optimizer and a closure for one forward + backward + step."""

    def __init__(self, name: str, args, data: dict):
        self.name = name
        self.model = make_model(name, args)
        self.params = sum(p.numel() for p in self.model.parameters())
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=LR)
        self.forward = torch.compile(self.model) if name.endswith("-compile") else self.model
        self.data = data
        device_type = torch.device(args.device).type
        self.autocast = (torch.autocast(device_type, dtype=torch.bfloat16) if args.bf16
                         else nullcontext())
        self.loss = None

    def _loss(self) -> torch.Tensor:
        d = self.data
        if self.name == "hf":
            out = self.forward(states=d["states"], actions=d["actions_onehot"],
                               returns_to_go=d["returns_to_go"], timesteps=d["timesteps"],
                               attention_mask=d["attention_mask"], return_dict=True)
            logits = out.action_preds
            return F.cross_entropy(logits.reshape(-1, NUM_ACTIONS).float(),
                                   d["labels"].reshape(-1))
        return self.forward(returns_to_go=d["returns_to_go"], states=d["states"],
                            actions=d["actions"], timesteps=d["timesteps"],
                            attention_mask=d["attention_mask"], labels=d["labels"]).loss

    def step(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        with self.autocast:
            loss = self._loss()
        loss.backward()
        self.opt.step()
        self.loss = loss.detach()

    def trained_params(self) -> int:
        """Parameters that got a gradient (HF's unused return/state heads and wte do not)."""
        return sum(p.numel() for p in self.model.parameters() if p.grad is not None)
