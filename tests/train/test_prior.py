"""Priors: a fine-tuned model starts out as its prior; grammar fit; the shipped prior."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rdkit import Chem

from dt.train.checkpoint import load_model
from dt.train.prior import (CONDITIONAL_PRIOR, DEFAULT_PRIOR, PriorError, action_map, grammar_misfit,
                      load_prior, merge_normalization)
from dt.generate.policy import Policy
from dt.generate.config import GenerationConfig
from dt.generate.rollout import rollout
from dt.mdp.scorer import Scorer
from dt.data.sequences import SequenceSpec, TrajectoryCollator, TrajectoryWindows, make_spec
from dt.data.dataset import load_trajectories
from dt.train.trainer import PRIOR_LEARNING_RATE, ModelArguments, _from_prior, choose_prior

ROOT = Path(__file__).resolve().parents[2]


def test_a_fine_tuned_model_starts_with_the_priors_logits(tiny_prior, tiny_dataset):
    prior = load_prior(tiny_prior)
    data = load_trajectories(str(tiny_dataset))
    spec = make_spec(data.train, data.meta.features, 64)
    ft_data, ft_spec, model = _from_prior(data, prior, str(tiny_prior),
                                          ModelArguments(return_dropout=0.2), spec)
    model.eval()
    batch = TrajectoryCollator()([TrajectoryWindows(ft_data.train, ft_spec)[i] for i in range(6)])
    # The prior sees the same steps through its own features: those it was trained on.
    prior_spec = SequenceSpec.from_json(prior.config.metadata["sequence"])
    names = data.meta.features["names"]
    cols = [names.index(n) for n in prior.config.metadata["features"]["names"]]
    raw = _raw_states(ft_data, 6, batch)  # [6, T, D] unnormalised, padded like the batch
    with torch.no_grad():
        expected = prior(None, prior_spec.normalize_states(raw[..., cols]), batch["actions"],
                         batch["timesteps"], attention_mask=batch["attention_mask"]).logits
        for returns in (batch["returns_to_go"], batch["returns_to_go"] + 3.0):
            got = model(returns, batch["states"], batch["actions"], batch["timesteps"],
                        attention_mask=batch["attention_mask"]).logits
            real = batch["attention_mask"].bool()
            torch.testing.assert_close(got[real], expected[real], atol=1e-5, rtol=0)
        # the unconditional (null-return) policy starts as the prior too
        got = model(batch["returns_to_go"], batch["states"], batch["actions"],
                    batch["timesteps"], attention_mask=batch["attention_mask"],
                    drop_returns=torch.ones(6, dtype=torch.bool)).logits
        torch.testing.assert_close(got[real], expected[real], atol=1e-5, rtol=0)
    # the prior's normalisation is kept for the features it knows
    for j in cols:
        k = prior.config.metadata["features"]["names"].index(names[j])
        assert ft_spec.state_mean[j] == prior_spec.state_mean[k]
    # the model speaks the prior's grammar, with the dataset's ring and closure sizes added
    grammar, pg = model.config.metadata["grammar"], prior.config.metadata["grammar"]
    assert grammar["tokens"] == pg["tokens"] and grammar["roles"] == pg["roles"]
    assert set(data.meta.grammar["closure_sizes"]) <= set(grammar["closure_sizes"])
    assert model.config.metadata["prior"]["path"] == str(tiny_prior)


def _raw_states(data, n, batch):
    """Unnormalised states of the first n training windows, padded like ``batch``."""
    out = torch.zeros_like(batch["states"])
    for i in range(n):
        lo, hi = data.train.offsets[i], data.train.offsets[i + 1]
        m = min(hi - lo, out.shape[1])
        out[i, :m] = torch.from_numpy(data.train.states[lo:lo + m])
    return out


def test_grammar_misfit_names_the_missing_tokens(tiny_prior, tiny_dataset):
    prior = load_prior(tiny_prior)
    pg = prior.config.metadata["grammar"]
    data = load_trajectories(str(tiny_dataset))
    meta = copy.deepcopy(data.meta)
    meta.grammar["tokens"] = meta.grammar["tokens"] + ["[Se]"]
    meta.grammar["roles"]["atom"] = meta.grammar["roles"]["atom"] + ["[Se]"]
    assert grammar_misfit(meta.grammar, pg) == ["tokens [Se]"]
    with pytest.raises(PriorError, match=r"lacks tokens \[Se\]") as err:
        choose_prior(str(tiny_prior), meta)
    assert "\n" not in str(err.value)
    # auto falls back to training from scratch, and says why
    import dt.train.trainer as training
    prior_path, cond_path = training.DEFAULT_PRIOR, training.CONDITIONAL_PRIOR
    try:
        training.DEFAULT_PRIOR = Path(tiny_prior)
        training.CONDITIONAL_PRIOR = Path(tiny_prior) / "absent"
        model, note, _ = choose_prior("auto", meta)
        assert model is None and "does not fit" in note and "[Se]" in note
        model, note, _ = choose_prior("auto", data.meta)
        fits = not grammar_misfit(data.meta.grammar, pg)
        assert (model is not None) == fits
    finally:
        training.DEFAULT_PRIOR, training.CONDITIONAL_PRIOR = prior_path, cond_path
    mapping = action_map(data.meta.grammar, data.meta.grammar)
    assert mapping.tolist() == list(range(len(mapping)))


def test_a_prior_is_refused_where_it_does_not_belong(tiny_model, tiny_prior, tiny_prior_dataset):
    with pytest.raises(PriorError, match="not a prior"):
        load_prior(tiny_model)
    with pytest.raises(PriorError, match="needs a dataset with objectives"):
        choose_prior(str(tiny_prior), load_trajectories(str(tiny_prior_dataset)).meta)
    assert choose_prior("none", load_trajectories(str(tiny_prior_dataset)).meta)[0] is None


def test_merge_normalization_keeps_the_priors_statistics(tiny_prior, tiny_dataset):
    prior = load_prior(tiny_prior)
    data = load_trajectories(str(tiny_dataset))
    spec = make_spec(data.train, data.meta.features, 64)
    merged = merge_normalization(spec, data.meta.features["names"], prior)
    names = data.meta.features["names"]
    j = names.index("obj_qed")
    assert merged.state_mean[j] == spec.state_mean[j]  # the prior has no objective feature
    assert merged.return_scale == spec.return_scale


@pytest.mark.slow
def test_the_shipped_prior_samples_valid_molecules_of_the_corpus_elements():
    prior = Policy.load(DEFAULT_PRIOR)
    assert not prior.conditional
    assert (DEFAULT_PRIOR / "README.md").is_file()
    size = sum(p.stat().st_size for p in DEFAULT_PRIOR.iterdir() if p.is_file())
    assert size <= 25 * 2**20
    elements = {prior.grammar._info[prior.grammar.token_to_id[t]].element
                for t in prior.grammar.roles["atom"]}
    with Scorer(prior.objectives) as scorer:
        res = rollout(prior, np.zeros((32, 0)), GenerationConfig(seed=0), scorer)
    for r in res:
        mol = Chem.MolFromSmiles(r.smiles)
        assert mol is not None and mol.GetNumAtoms() > 0, r.smiles
        assert {a.GetSymbol() for a in mol.GetAtoms()} <= elements, r.smiles
    # a rollout may be cut at the grammar's 60-token limit (1 of these 32 is)
    assert sum(r.stopped for r in res) >= 28
    assert elements <= {"C", "N", "O", "S", "F", "Cl", "Br"}  # MOSES's elements


@pytest.mark.slow
def test_train_script_fine_tunes_the_shipped_prior_by_default(tiny_dataset, tmp_path):
    out = tmp_path / "ft"
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--dataset", str(tiny_dataset),
                        "--output_dir", str(out), "--max_steps", "2", "--eval_strategy", "no",
                        "--save_strategy", "no", "--disable_tqdm", "true",
                        "--calibrate_rollouts", "2", "--return_dropout", "0.1"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600,
                       env={"HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1",
                            "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "fine-tuned from the conditional prior" in r.stdout and "guidance weight" in r.stdout
    model = load_model(out)
    prior = load_model(DEFAULT_PRIOR)
    assert model.config.hidden_size == prior.config.hidden_size
    assert model.config.metadata["sampling"]["guidance"] in (1.0, 2.0, 4.0)
    # unset --dropout and --learning_rate: the prior's own dropout (the shipped ones have
    # none) and the gentler fine-tuning peak
    cond = load_model(CONDITIONAL_PRIOR)
    assert model.config.dropout == cond.config.dropout == 0.0
    recorded = json.loads((out / "training_args.json").read_text())
    assert recorded["learning_rate"] == PRIOR_LEARNING_RATE == 3e-5
    # dense QED is not the prior's terminal QED: its return input learns at the scratch rate
    assert "peak learning rate 3e-05, the return input's 0.0006" in r.stdout


def _perturbed(prior_dir):
    """The conditional prior with random return weights and null vectors: a few training
    steps leave them near 0, which would let a wrong fold pass."""
    prior = load_prior(prior_dir)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in (prior.embed_return.weight, prior.embed_return.bias, prior.null_objectives):
            p.copy_(torch.randn(p.shape, generator=g))
    return prior


@pytest.mark.parametrize("rewards", ["terminal", "dense"])
def test_fine_tuning_a_conditional_prior_starts_as_it_on_the_shared_objective(
        tiny_conditional_prior, tmp_path_factory, rewards):
    from tests.conftest import _build
    prior = _perturbed(tiny_conditional_prior)
    data = load_trajectories(str(_build(tmp_path_factory, f"qed-{rewards}", max_molecules=30,
                                        objective="qed", rewards=rewards, val_fraction=0.2)))
    spec = make_spec(data.train, data.meta.features, 64)
    ft_data, ft_spec, model = _from_prior(data, prior, str(tiny_conditional_prior),
                                          ModelArguments(return_dropout=0.2), spec)
    model.eval()
    prior_spec = SequenceSpec.from_json(prior.config.metadata["sequence"])
    shared = rewards == "terminal"  # dense QED returns mean something else: not shared
    assert model.config.metadata["prior"]["objectives"] == (["qed"] if shared else [None])
    assert (ft_spec.return_scale[0] == prior_spec.return_scale[0]) == shared
    # the prior's terminal returns were centred in training; a shared slot keeps its shift
    assert prior_spec.return_shift is not None and all(prior_spec.return_shift)
    if shared:
        assert ft_spec.return_shift[0] == prior_spec.return_shift[0]
    else:  # dense returns are not centred
        assert ft_spec.return_shift is None
    batch = TrajectoryCollator()([TrajectoryWindows(ft_data.train, ft_spec)[i] for i in range(5)])
    raw = _raw_states(ft_data, 5, batch)
    names = data.meta.features["names"]
    prior_names = prior.config.metadata["features"]["names"]
    # the prior's inputs: its own features (obj_logp, always 0 in its data, the dataset lacks)
    prior_raw = torch.zeros(*raw.shape[:2], len(prior_names))
    for k, n in enumerate(prior_names):
        if n in names and not (n == "obj_qed" and not shared):
            prior_raw[..., k] = raw[..., names.index(n)]
    states = prior_spec.normalize_states(prior_raw)
    real = batch["attention_mask"].bool()
    b = batch["returns_to_go"].shape[0]
    for returns in (batch["returns_to_go"], batch["returns_to_go"] + 1.5):
        prior_returns = torch.cat([returns, torch.full_like(returns, 7.0)], -1)  # logp: masked
        mask = torch.tensor([[not shared, True]] * b)
        with torch.no_grad():
            expected = prior(prior_returns, states, batch["actions"], batch["timesteps"],
                             attention_mask=batch["attention_mask"], mask_objectives=mask).logits
            got = model(returns, batch["states"], batch["actions"], batch["timesteps"],
                        attention_mask=batch["attention_mask"]).logits
        torch.testing.assert_close(got[real], expected[real], atol=1e-5, rtol=0)
    # the null return is the prior with every objective masked
    with torch.no_grad():
        expected = prior(prior_returns, states, batch["actions"], batch["timesteps"],
                         attention_mask=batch["attention_mask"],
                         mask_objectives=torch.ones(b, 2, dtype=torch.bool)).logits
        got = model(returns, batch["states"], batch["actions"], batch["timesteps"],
                    attention_mask=batch["attention_mask"],
                    drop_returns=torch.ones(b, dtype=torch.bool)).logits
    torch.testing.assert_close(got[real], expected[real], atol=1e-5, rtol=0)
    # and the conditioning differs from the unconditional policy where the slot is shared
    with torch.no_grad():
        cond = model(batch["returns_to_go"] + 1.5, batch["states"], batch["actions"],
                     batch["timesteps"], attention_mask=batch["attention_mask"]).logits
    assert (not torch.allclose(cond[real], got[real], atol=1e-3)) == shared


def test_a_model_without_objective_masking_is_not_a_prior(tiny_guided_model):
    with pytest.raises(PriorError, match="without --objective_dropout"):
        load_prior(tiny_guided_model)


def test_restrict_gives_the_prior_on_a_subset_and_unconditionally(tiny_conditional_prior):
    from dt.train.prior import restrict
    prior = _perturbed(tiny_conditional_prior)
    model = restrict(prior, ["logp"])
    meta = model.config.metadata
    assert meta["objectives"]["objectives"] == [{"name": "logp"}]
    assert "obj_qed" not in meta["features"]["names"] and "obj_logp" in meta["features"]["names"]
    assert model.config.state_dim == len(meta["features"]["names"]) == prior.config.state_dim - 1
    g = torch.Generator().manual_seed(1)
    b, t = 3, 5
    states = torch.randn(b, t, prior.config.state_dim, generator=g)
    for n in ("obj_qed", "obj_logp"):  # terminal objectives' features: always 0
        states[..., prior.config.metadata["features"]["names"].index(n)] = 0.0
    keep = [j for j, n in enumerate(prior.config.metadata["features"]["names"]) if n != "obj_qed"]
    actions = torch.randint(0, prior.config.num_actions, (b, t), generator=g)
    steps = torch.arange(t).expand(b, t)
    r = torch.randn(b, t, 2, generator=g)
    with torch.no_grad():
        for mask, drop in (([True, False], False), ([True, True], True)):
            want = prior(r, states, actions, steps,
                         mask_objectives=torch.tensor([mask] * b)).logits
            got = model(r[..., 1:], states[..., keep], actions, steps,
                        drop_returns=torch.full((b,), drop)).logits
            torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    with pytest.raises(PriorError, match="cannot condition it on tpsa"):
        restrict(prior, ["tpsa"])
    with pytest.raises(PriorError, match="objectives are none"):
        restrict(load_prior(DEFAULT_PRIOR), ["qed"])


def test_auto_prefers_the_conditional_prior(
        tiny_conditional_prior, tiny_prior, tiny_dataset, tmp_path_factory, monkeypatch):
    import dt.train.trainer as training
    from tests.conftest import _build
    monkeypatch.setattr(training, "CONDITIONAL_PRIOR", Path(tiny_conditional_prior))
    monkeypatch.setattr(training, "DEFAULT_PRIOR", Path(tiny_prior))
    terminal = load_trajectories(str(_build(tmp_path_factory, "qed-term", max_molecules=20,
                                            objective="qed", rewards="terminal")))
    prior, note, path = choose_prior("auto", terminal.meta)
    assert path == str(tiny_conditional_prior) and prior.config.return_dim == 2
    assert "conditional prior" in note and "qed" in note
    # dense QED is not the conditional prior's (terminal) QED: nothing shared, still that prior
    prior, note, path = choose_prior("auto", load_trajectories(str(tiny_dataset)).meta)
    assert path == str(tiny_conditional_prior) and "none of its objectives shared" in note
    # without a conditional prior the return-free one is chosen
    monkeypatch.setattr(training, "CONDITIONAL_PRIOR", Path(tiny_dataset))
    prior, note, path = choose_prior("auto", terminal.meta)
    assert path == str(tiny_prior) and prior.config.return_dim == 0
    assert note == f"fine-tuned from the prior {tiny_prior}"


def test_the_shipped_conditional_prior_samples_and_conditions():
    from dt.train.prior import CONDITIONAL_PRIOR
    prior = load_prior(CONDITIONAL_PRIOR)
    names = [o["name"] for o in prior.config.metadata["objectives"]["objectives"]]
    assert names == ["qed", "sa", "logp", "tpsa"] and prior.has_null_objectives
    assert prior.config.metadata["objectives"]["rewards"] == "terminal"
    assert (CONDITIONAL_PRIOR / "README.md").is_file()
    assert sum(p.stat().st_size for p in CONDITIONAL_PRIOR.iterdir() if p.is_file()) <= 25 * 2**20
    # the grammar is the return-free prior's, so a dataset that fits one fits both
    assert prior.config.metadata["grammar"]["tokens"] == \
        load_prior(DEFAULT_PRIOR).config.metadata["grammar"]["tokens"]
    policy = Policy.load(CONDITIONAL_PRIOR).restricted(["logp"])
    cfg = GenerationConfig(seed=0, guidance=1.0, temperature=0.7)
    with Scorer(policy.objectives) as scorer:
        low = rollout(policy, np.full((32, 1), 1.0), cfg, scorer)
        high = rollout(policy, np.full((32, 1), 4.0), cfg, scorer)
    for r in low + high:
        assert Chem.MolFromSmiles(r.smiles) is not None, r.smiles
    # logP conditioning is learned: 3 units apart in the target give well apart compounds
    assert np.mean([r.achieved[0] for r in high]) - np.mean([r.achieved[0] for r in low]) > 1.0
