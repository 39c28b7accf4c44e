"""Tests for dt/model.py, at tiny odd sizes so that shape bugs cannot hide."""

import json

import numpy as np
import pytest
import torch

from dt.model import (
    DecisionTransformerConfig,
    DecisionTransformerModel,
    load_model,
    select_cache,
)

B, T, H, D, A, R = 3, 7, 24, 5, 11, 2
LAYOUTS = ["triple", "single"]


def make_model(layout: str, **overrides) -> DecisionTransformerModel:
    torch.manual_seed(0)
    kwargs = {
        "state_dim": D,
        "num_actions": A,
        "return_dim": R,
        "hidden_size": H,
        "n_layer": 2,
        "n_head": 2,
        "max_timestep": 16,
        "context_steps": T,
        "token_layout": layout,
        **overrides,
    }
    return DecisionTransformerModel(DecisionTransformerConfig(**kwargs)).eval()


def make_batch(seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, A, (B, T), generator=g)
    return {
        "returns_to_go": torch.randn(B, T, R, generator=g),
        "states": torch.randn(B, T, D, generator=g),
        "actions": actions,
        "timesteps": torch.arange(T).expand(B, T) + torch.tensor([[0], [3], [5]]),
        "attention_mask": torch.ones(B, T, dtype=torch.long),
        "labels": actions.clone(),
    }


@pytest.mark.parametrize("layout", LAYOUTS)
def test_logits_shape_and_token_count(layout):
    model = make_model(layout)
    seen = {}

    def hook(module, args, kwargs):
        seen["shape"] = tuple(kwargs["inputs_embeds"].shape)

    handle = model.backbone.register_forward_pre_hook(hook, with_kwargs=True)
    out = model(**make_batch())
    handle.remove()
    assert out.logits.shape == (B, T, A)
    tokens = 3 * T if layout == "triple" else T
    assert seen["shape"] == (B, tokens, H)
    assert out.loss.ndim == 0


def test_position_embedding_is_zero_and_has_no_parameters():
    model = make_model("triple")
    assert not any("wpe" in name for name, _ in model.named_parameters())
    assert not any("wpe" in name for name in model.state_dict())
    zeros = model.backbone.wpe(torch.arange(5)[None])
    assert zeros.abs().sum() == 0


@pytest.mark.parametrize("layout", LAYOUTS)
def test_padding_is_ignored(layout):
    model = make_model(layout)
    batch = make_batch()
    pad = 3  # the last 3 steps of row 1 are padding
    batch["attention_mask"][1, -pad:] = 0
    batch["labels"][1, -pad:] = -100
    out = model(**batch)

    changed = {k: v.clone() for k, v in batch.items()}
    changed["returns_to_go"][1, -pad:] = 100.0
    changed["states"][1, -pad:] = -50.0
    changed["actions"][1, -pad:] = -100  # padded action inputs may even be invalid ids
    out2 = model(**changed)

    real = batch["attention_mask"].bool()
    torch.testing.assert_close(out2.logits[real], out.logits[real], atol=1e-6, rtol=0)
    torch.testing.assert_close(out2.loss, out.loss, atol=1e-6, rtol=0)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_loss_is_cross_entropy_over_kept_labels(layout):
    model = make_model(layout)
    batch = make_batch()
    batch["labels"][0, 2] = -100
    batch["labels"][2, -2:] = -100
    out = model(**batch)
    keep = batch["labels"] != -100
    logp = torch.log_softmax(out.logits[keep], dim=-1)
    hand = -logp[torch.arange(int(keep.sum())), batch["labels"][keep]].mean()
    torch.testing.assert_close(out.loss, hand, atol=1e-6, rtol=0)

    # Trainer's gradient-accumulation contract: summed loss over its global label count.
    out_sum = model(**batch, num_items_in_batch=torch.tensor(40))
    torch.testing.assert_close(out_sum.loss, hand * keep.sum() / 40, atol=1e-6, rtol=0)


def test_no_labels_no_loss_and_tuple_output():
    model = make_model("triple")
    batch = make_batch()
    del batch["labels"]
    out = model(**batch)
    assert out.loss is None
    logits = model(**batch, return_dict=False)[0]
    torch.testing.assert_close(logits, out.logits)


def rollout(model, batch, drop_after=None, keep=None, static=False):
    """Closed-loop generation_step over all T steps (a DynamicCache, or with `static` our
    preallocated RolloutCache); optionally keep only rows `keep` after step `drop_after`."""
    cache = model.new_cache(B, T) if static else None
    rows, logits = torch.arange(B), []
    for t in range(T):
        prev = None if t == 0 else batch["actions"][rows, t - 1]
        step_logits, cache = model.generation_step(
            batch["returns_to_go"][rows, t],
            batch["states"][rows, t],
            prev,
            batch["timesteps"][rows, t],
            cache,
        )
        logits.append(step_logits)
        if drop_after is not None and t == drop_after:
            local = torch.nonzero(torch.isin(rows, keep)).squeeze(1)
            cache = select_cache(cache, local)
            rows = rows[local]
    return logits, cache


@pytest.mark.parametrize("static", [False, True], ids=["dynamic", "static"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_cached_generation_matches_full_forward(layout, static):
    model = make_model(layout)
    batch = make_batch()
    full = model(**batch).logits
    logits, cache = rollout(model, batch, static=static)
    assert all(step.shape == (B, A) for step in logits)
    torch.testing.assert_close(torch.stack(logits, dim=1), full, atol=1e-5, rtol=0)
    tokens_in_cache = 3 * T - 1 if layout == "triple" else T  # a_T is never fed
    assert cache.get_seq_length() == tokens_in_cache


@pytest.mark.parametrize("static", [False, True], ids=["dynamic", "static"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_select_cache_drops_rows(layout, static):
    model = make_model(layout)
    batch = make_batch()
    reference, _ = rollout(model, batch)
    keep = torch.tensor([0, 2])
    dropped, cache = rollout(model, batch, drop_after=3, keep=keep, static=static)
    if static:
        assert cache.batch_size == 2
    for t in range(4, T):
        assert dropped[t].shape == (2, A)
        torch.testing.assert_close(dropped[t], reference[t][keep], atol=1e-5, rtol=0)
    assert select_cache(None, keep) is None


@pytest.mark.parametrize("layout", LAYOUTS)
def test_rollout_cache_keep_moves_only_the_dropped_rows(layout):
    model = make_model(layout)
    batch = make_batch()
    reference, _ = rollout(model, batch)
    mask = np.array([False, True, True, False])[:B]
    cache, rows = model.new_cache(B, T), np.arange(B)
    for t in range(T):
        prev = None if t == 0 else batch["actions"][rows, t - 1]
        logits, cache = model.generation_step(batch["returns_to_go"][rows, t],
                                              batch["states"][rows, t], prev,
                                              batch["timesteps"][rows, t], cache)
        torch.testing.assert_close(logits, reference[t][rows], atol=1e-5, rtol=0)
        if t == 2:
            order = cache.keep(mask)
            # row 2 (kept, beyond the first two slots) fills the hole row 0 left; row 1 stays
            assert order.tolist() == [2, 1] and cache.batch_size == 2
            rows = rows[order]
    with pytest.raises(ValueError, match="mask has 3 rows"):
        cache.keep(np.ones(3, dtype=bool))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_static_cache_rejects_overflow_and_wrong_batch(layout):
    model = make_model(layout)
    batch = make_batch()
    args = (batch["returns_to_go"][:, 0], batch["states"][:, 0], None, batch["timesteps"][:, 0])
    cache = model.new_cache(B, 1)
    model.generation_step(*args, cache)
    with pytest.raises(ValueError, match="cache full"):
        model.generation_step(args[0], args[1], batch["actions"][:, 0], args[3] + 1, cache)
    with pytest.raises(ValueError, match="rows but the cache holds"):
        model.generation_step(*(x[:1] if x is not None else None for x in args),
                              model.new_cache(B, 4))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_save_and_load_round_trip(tmp_path, layout):
    metadata = {"grammar": {"vocab": ["[C]", "[O]", "STOP"]}, "return_scale": 0.5}
    model = make_model(layout, metadata=metadata)
    model.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").is_file()
    assert (tmp_path / "model.safetensors").is_file()

    loaded = load_model(str(tmp_path))
    assert not loaded.training
    assert loaded.config.metadata == metadata
    assert loaded.config.token_layout == layout
    batch = make_batch()
    torch.testing.assert_close(loaded(**batch).logits, model(**batch).logits, atol=0, rtol=0)
    assert loaded.backbone.wpe(torch.arange(4)[None]).abs().sum() == 0


def test_load_model_errors(tmp_path):
    with pytest.raises(ValueError, match="not found") as missing:
        load_model(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="config.json") as empty:
        load_model(str(tmp_path))

    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    with pytest.raises(ValueError, match="model_type 'gpt2'") as wrong:
        load_model(str(other))

    no_weights = tmp_path / "no_weights"
    make_model("single").config.save_pretrained(no_weights)
    with pytest.raises(ValueError, match="model.safetensors") as weightless:
        load_model(str(no_weights))

    for err in (missing, empty, wrong, weightless):
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_timesteps_beyond_table_are_clamped(layout):
    model = make_model(layout, max_timestep=4)
    batch = make_batch()
    batch["timesteps"] = batch["timesteps"] + 1000
    out = model(**batch)
    clamped = dict(batch, timesteps=torch.full((B, T), 3))
    torch.testing.assert_close(out.logits, model(**clamped).logits, atol=1e-6, rtol=0)
    logits, _ = model.generation_step(
        batch["returns_to_go"][:, 0], batch["states"][:, 0], None, batch["timesteps"][:, 0]
    )
    assert logits.shape == (B, A)


def test_training_step_gives_gradients():
    model = make_model("triple").train()
    model(**make_batch()).loss.backward()
    # Every parameter gets a gradient (no unused tables), as distributed training requires.
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert missing == []


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="token_layout"):
        DecisionTransformerConfig(token_layout="pairs")
    with pytest.raises(ValueError, match="divisible"):
        DecisionTransformerConfig(hidden_size=25, n_head=2)


def test_rollout_cache_refuses_misuse():
    model = make_model("single")
    batch = make_batch()
    args = (batch["returns_to_go"][:, 0], batch["states"][:, 0])
    ts = batch["timesteps"][:, 0]
    cache = model.new_cache(B, 4)
    with pytest.raises(ValueError, match="exactly when the cache is empty"):
        model.generation_step(*args, batch["actions"][:, 0], ts, cache)  # a_{t-1} at t == 0
    model.generation_step(*args, None, ts, cache)
    with pytest.raises(ValueError, match="exactly when the cache is empty"):
        model.generation_step(*args, None, ts + 1, cache)  # a second "first" step
    model.train()
    with pytest.raises(ValueError, match="model.eval"):
        model.new_cache(B, 4)
