"""Tests for dt/model.py, at tiny odd sizes so that shape bugs cannot hide."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dt.model import (
    DecisionTransformerConfig,
    DecisionTransformerModel,
    attend,
)

B, T, H, D, A, R = 3, 7, 24, 5, 11, 2
ROOT = Path(__file__).resolve().parent.parent


def make_model(**overrides) -> DecisionTransformerModel:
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


def test_logits_shape_and_token_count():
    model = make_model()
    seen = {}

    def hook(module, args):
        seen["shape"] = tuple(args[0].shape)

    handle = model.blocks[0].register_forward_pre_hook(hook)
    out = model(**make_batch())
    handle.remove()
    assert out.logits.shape == (B, T, A)
    assert seen["shape"] == (B, T, H)  # one token a step
    assert out.loss.ndim == 0


def test_no_position_embedding_only_timesteps():
    """The same steps give the same logits wherever they sit in the window: shifting a
    window's content by one token position changes nothing but what it sees."""
    model = make_model()
    assert not any("wpe" in name or "position" in name for name in model.state_dict())
    batch = make_batch()
    full = model(**batch).logits
    tail = {k: v[:, :1] for k, v in batch.items()}  # step 0 alone, at window position 0
    torch.testing.assert_close(model(**tail).logits[:, 0], full[:, 0], atol=1e-6, rtol=0)


def test_attention_known_answer():
    """Two tokens, one head of width 1: q = k = [1, 2], v = [10, 20]. Token 0 sees only
    itself; token 1 weights v by softmax([1*2, 2*2]) = softmax([2, 4])."""
    q = torch.tensor([1.0, 2.0]).view(1, 1, 2, 1)
    v = torch.tensor([10.0, 20.0]).view(1, 1, 2, 1)
    w = torch.softmax(torch.tensor([2.0, 4.0]), 0)
    expected = torch.tensor([10.0, float(w[0] * 10 + w[1] * 20)]).view(1, 1, 2, 1)
    torch.testing.assert_close(attend(q, q, v, past=0), expected, atol=1e-6, rtol=0)
    # the cached path: token 1 as the one new query after token 0 in the cache
    torch.testing.assert_close(attend(q[:, :, 1:], q, v, past=1), expected[:, :, 1:],
                               atol=1e-6, rtol=0)
    # two new queries after one cached token: causal among the new ones
    k3 = torch.tensor([0.0, 1.0, 2.0]).view(1, 1, 3, 1)
    v3 = torch.tensor([5.0, 10.0, 20.0]).view(1, 1, 3, 1)
    out = attend(q, k3, v3, past=1)
    w0 = torch.softmax(torch.tensor([0.0, 1.0]), 0)  # query 1 over keys 0, 1
    w1 = torch.softmax(torch.tensor([0.0, 2.0, 4.0]), 0)  # query 2 over keys 0, 1, 2
    torch.testing.assert_close(out.flatten(), torch.stack([w0 @ v3.flatten()[:2],
                                                           w1 @ v3.flatten()]), atol=1e-5, rtol=0)


def test_padding_is_ignored():
    model = make_model()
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


def test_loss_is_cross_entropy_over_kept_labels():
    model = make_model()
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
    model = make_model()
    batch = make_batch()
    del batch["labels"]
    out = model(**batch)
    assert out.loss is None
    logits = model(**batch, return_dict=False)[0]
    torch.testing.assert_close(logits, out.logits)


def rollout(model, batch, drop_after=None, keep=None, guidance=None):
    """Closed-loop generation_step over all T steps through a RolloutCache; optionally keep
    only rows `keep` after step `drop_after`."""
    cache = model.new_cache(B, T, guidance=guidance is not None)
    rows, logits = torch.arange(B), []
    for t in range(T):
        prev = None if t == 0 else batch["actions"][rows, t - 1]
        rtg = batch["returns_to_go"][rows, t] if model.config.return_dim else None
        logits.append(model.generation_step(rtg, batch["states"][rows, t], prev,
                                            batch["timesteps"][rows, t], cache,
                                            guidance=guidance))
        if drop_after is not None and t == drop_after:
            local = torch.nonzero(torch.isin(rows, keep)).squeeze(1)
            cache.select(local)
            rows = rows[local]
    return logits, cache


def test_cached_generation_matches_full_forward():
    model = make_model()
    batch = make_batch()
    full = model(**batch).logits
    logits, cache = rollout(model, batch)
    assert all(step.shape == (B, A) for step in logits)
    torch.testing.assert_close(torch.stack(logits, dim=1), full, atol=1e-5, rtol=0)
    assert cache.length == T and cache.capacity == T  # one token a step


def test_the_cache_holds_the_weights_of_the_moment_it_was_made():
    """The cached step multiplies by [in, out] copies of the block weights; they equal the
    parameters' transposes, carry no gradient, and stepping with them gives the same logits
    as stepping with the parameters' own (transposed) views."""
    model = make_model().eval()
    cache = model.new_cache(B, T)
    for block, w in zip(model.blocks, cache.weights):
        for name, copy in w._asdict().items():
            weight = getattr(block, name).weight
            assert copy.is_contiguous() and not copy.requires_grad
            assert copy.data_ptr() != weight.data_ptr()
            torch.testing.assert_close(copy, weight.t(), atol=0, rtol=0)
    batch = make_batch()
    with torch.no_grad():
        fast, _ = rollout(model, batch)
        views = model.new_cache(B, T)
        views.weights = None  # the parameters' transposed views instead of the copies
        slow = [model.generation_step(batch["returns_to_go"][:, t], batch["states"][:, t],
                                      None if t == 0 else batch["actions"][:, t - 1],
                                      batch["timesteps"][:, t], views) for t in range(T)]
    torch.testing.assert_close(torch.stack(fast), torch.stack(slow), atol=1e-6, rtol=0)
    with torch.no_grad():  # a later weight update does not reach a cache made before it
        model.blocks[0].qkv.weight.add_(1.0)
    assert not torch.equal(cache.weights[0].qkv, model.blocks[0].qkv.weight.t())


@pytest.mark.parametrize("guidance", [None, 2.0])
def test_select_drops_rows(guidance):
    model = make_model(return_dropout=0.1)
    batch = make_batch()
    reference, _ = rollout(model, batch, guidance=guidance)
    keep = torch.tensor([0, 2])
    dropped, cache = rollout(model, batch, drop_after=3, keep=keep, guidance=guidance)
    assert cache.batch_size == 2 and cache.rows == (4 if guidance else 2)
    for t in range(4, T):
        assert dropped[t].shape == (2, A)
        torch.testing.assert_close(dropped[t], reference[t][keep], atol=1e-5, rtol=0)


def test_return_free_model_cached_matches_full():
    model = make_model(return_dim=0)
    assert not any("return" in n for n in model.state_dict())
    batch = make_batch()
    del batch["returns_to_go"]
    full = model(None, **batch).logits
    logits, _ = rollout(model, dict(batch, returns_to_go=None))
    torch.testing.assert_close(torch.stack(logits, 1), full, atol=1e-5, rtol=0)


def test_guidance_zero_is_unconditional_and_one_is_conditional():
    model = make_model(return_dropout=0.2)
    with torch.no_grad():  # trained weights are larger than the initial ones
        for p in model.parameters():
            p.normal_(0, 0.3)
    batch = make_batch()
    cond = model(**batch).logits
    uncond = model(**batch, drop_returns=torch.ones(B, dtype=torch.bool)).logits
    assert (cond - uncond).abs().max() > 0.1  # the two policies differ
    w1, _ = rollout(model, batch, guidance=1.0)
    w0, _ = rollout(model, batch, guidance=0.0)
    w3, _ = rollout(model, batch, guidance=3.0)
    torch.testing.assert_close(torch.stack(w1, 1), cond, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.stack(w0, 1), uncond, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.stack(w3, 1), uncond + 3 * (cond - uncond), atol=1e-4, rtol=0)
    # the unconditional policy does not depend on the return
    other = dict(batch, returns_to_go=batch["returns_to_go"] + 5)
    torch.testing.assert_close(
        model(**other, drop_returns=torch.ones(B, dtype=torch.bool)).logits, uncond)


def test_return_dropout_drops_whole_rows_in_training():
    model = make_model(return_dropout=0.5, dropout=0.0).train()
    batch = make_batch()
    torch.manual_seed(3)
    out = model(**batch).logits
    torch.manual_seed(3)
    drop = torch.rand(B) < 0.5
    torch.testing.assert_close(out, model(**batch, drop_returns=drop).logits)
    with pytest.raises(ValueError, match="return_dropout"):
        make_model().new_cache(B, T, guidance=True)


def test_rollout_cache_keep_moves_only_the_dropped_rows():
    model = make_model()
    batch = make_batch()
    reference, _ = rollout(model, batch)
    mask = np.array([False, True, True, False])[:B]
    cache, rows = model.new_cache(B, T), np.arange(B)
    for t in range(T):
        prev = None if t == 0 else batch["actions"][rows, t - 1]
        logits = model.generation_step(batch["returns_to_go"][rows, t],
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


def test_static_cache_rejects_overflow_and_wrong_batch():
    model = make_model()
    batch = make_batch()
    args = (batch["returns_to_go"][:, 0], batch["states"][:, 0], None, batch["timesteps"][:, 0])
    cache = model.new_cache(B, 1)
    model.generation_step(*args, cache)
    with pytest.raises(ValueError, match="cache full"):
        model.generation_step(args[0], args[1], batch["actions"][:, 0], args[3] + 1, cache)
    with pytest.raises(ValueError, match="rows but the cache holds"):
        model.generation_step(*(x[:1] if x is not None else None for x in args),
                              model.new_cache(B, 4))


def test_timesteps_beyond_table_are_clamped():
    model = make_model(max_timestep=4)
    batch = make_batch()
    batch["timesteps"] = batch["timesteps"] + 1000
    out = model(**batch)
    clamped = dict(batch, timesteps=torch.full((B, T), 3))
    torch.testing.assert_close(out.logits, model(**clamped).logits, atol=1e-6, rtol=0)
    logits = model.generation_step(
        batch["returns_to_go"][:, 0], batch["states"][:, 0], None, batch["timesteps"][:, 0],
        model.new_cache(B, 1))
    torch.testing.assert_close(logits, out.logits[:, 0], atol=1e-5, rtol=0)


def test_a_masked_objective_is_its_null_vector():
    model = make_model(return_dim=3, objective_dropout=0.5)
    with torch.no_grad():  # non-zero nulls and return weights: a known answer to check
        model.null_objectives.copy_(torch.randn(3, H, generator=torch.Generator().manual_seed(5)))
    batch = make_batch()
    batch["returns_to_go"] = torch.randn(B, T, 3, generator=torch.Generator().manual_seed(6))
    mask = torch.tensor([[False, True, False], [True, True, True], [False, False, False]])
    with torch.no_grad():
        out = model(**batch, mask_objectives=mask).logits
        # a masked objective's value is ignored
        other = {**batch, "returns_to_go": batch["returns_to_go"] + 5.0 * mask[:, None].float()}
        torch.testing.assert_close(model(**other, mask_objectives=mask).logits, out)
        # and its term of embed(R̂) is its null vector: the same logits from an unmasked
        # model whose return bias carries the nulls and whose masked inputs are 0
        e = model._returns(batch["returns_to_go"], None, mask)
        w, b = model.embed_return.weight, model.embed_return.bias
        by_hand = (b + (batch["returns_to_go"] * (~mask[:, None])) @ w.T
                   + (mask.float() @ model.null_objectives)[:, None])
        torch.testing.assert_close(e, by_hand)
    # no mask: every objective is used; a model without nulls refuses a mask
    torch.testing.assert_close(model._returns(batch["returns_to_go"], None),
                               model.embed_return(batch["returns_to_go"]))
    with pytest.raises(ValueError, match="objective_dropout"):
        make_model()(**make_batch(), mask_objectives=torch.zeros(B, R, dtype=torch.bool))
    with pytest.raises(ValueError, match="objective_dropout"):
        DecisionTransformerConfig(objective_dropout=1.0)


def test_objective_dropout_masks_single_objectives_in_training():
    model = make_model(return_dim=3, objective_dropout=0.5, dropout=0.0).train()
    batch = make_batch()
    batch["returns_to_go"] = torch.randn(B, T, 3, generator=torch.Generator().manual_seed(6))
    torch.manual_seed(3)
    out = model(**batch).logits
    torch.manual_seed(3)
    mask = torch.rand(B, 3) < 0.5
    assert mask.any() and not mask.all()  # the seed masks some objectives, not all
    torch.testing.assert_close(out, model(**batch, mask_objectives=mask).logits)


@pytest.mark.parametrize("return_dropout", [0.0, 0.3])
def test_training_step_gives_gradients(return_dropout):
    model = make_model(return_dropout=return_dropout,
                       objective_dropout=return_dropout).train()
    model(**make_batch()).loss.backward()
    # Every parameter gets a gradient (no unused tables), as distributed training requires.
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert missing == []


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="token layout 'pairs'"):
        DecisionTransformerConfig(token_layout="pairs")
    with pytest.raises(ValueError, match="divisible"):
        DecisionTransformerConfig(hidden_size=25, n_head=2)


def test_rollout_cache_refuses_misuse():
    model = make_model()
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


def test_the_one_layout_is_recorded_and_another_is_a_one_line_error(tmp_path):
    model = make_model()
    model.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["token_layout"] == "single"
    with pytest.raises(ValueError, match="older molDT") as err:
        DecisionTransformerConfig.from_dict({**config, "token_layout": "triple"})
    assert "python train.py" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("prior", ["moses", "moses-cond"])
def test_the_shipped_priors_configs_are_of_the_one_layout(prior):
    config = json.loads((ROOT / "priors" / prior / "config.json").read_text())
    assert DecisionTransformerConfig.from_dict(config).token_layout == "single"
