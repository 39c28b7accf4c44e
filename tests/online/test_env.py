"""The edit MDP as a Gymnasium environment (dt/online/env.py): the checker, masks, rewards against
the datasets' and RDKit's, start fragments, episode ends, oracle counting, grammar sources."""

from __future__ import annotations

import json
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from rdkit import Chem

from dt.chem.molecules import to_mol
from dt.online.env import (DEFAULT_GRAMMAR_SOURCE, ENV_ID, EnvError, IllegalActionError, MolEditEnv,
                    Oracle, load_grammar)
from dt.mdp.grammar import STOP
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.data.builder import rollout_episode


def _random_episode(env: MolEditEnv, rng: np.random.Generator, seed: int | None = None):
    """Run one episode with uniform legal actions; returns (actions, rewards, infos, obs)."""
    obs, info = env.reset(seed=seed)
    actions, rewards, infos, observations = [], [], [info], [obs]
    done = False
    while not done:
        a = int(rng.choice(np.flatnonzero(info["action_mask"])))
        obs, r, terminated, truncated, info = env.step(a)
        actions.append(a)
        rewards.append(r)
        infos.append(info)
        observations.append(obs)
        done = terminated or truncated
    return actions, rewards, infos, observations


def test_check_env_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gymnasium.make(ENV_ID, objective="qed").unwrapped)  # with a spec: render modes
        check_env(gymnasium.make(ENV_ID, objective="qed,logp", observation="dict",
                                 render_mode="ansi").unwrapped)
    assert not [str(w.message) for w in caught if "gymnasium" in w.filename], caught


def test_masks_equal_the_grammar_s_legal_actions_along_random_episodes():
    env = MolEditEnv("qed")
    grammar = env.grammar
    rng = np.random.default_rng(0)
    reading_index = 0
    for _ in range(20):
        actions, _, infos, _ = _random_episode(env, rng)
        state = grammar.new_state()
        for a, info in zip(actions, infos):
            np.testing.assert_array_equal(info["action_mask"], grammar.legal_mask(state))
            assert info["smiles"] == (state.smiles() or "")
            reading_index += state.reading_index
            grammar.apply(state, a)
        np.testing.assert_array_equal(env.action_masks(), grammar.legal_mask(state))
        assert actions[-1] == STOP  # the default max_steps never truncates
    assert reading_index > 0  # the branch/ring index masks were exercised too


def test_rewards_and_features_are_the_datasets_and_sum_to_the_rdkit_score():
    env = MolEditEnv("qed")
    qed = ObjectiveSet.parse("qed")
    rng = np.random.default_rng(1)
    for _ in range(15):
        actions, rewards, infos, observations = _random_episode(env, rng)
        final = infos[-1]["smiles"]
        # known answer: RDKit's QED of the final molecule (f(empty) = 0, STOP 0)
        assert sum(rewards) == pytest.approx(qed.score_mol(to_mol(final))[0], abs=1e-12)
        assert rewards[-1] == 0.0
        # the same states and rewards as the dataset builder's replay of those actions
        episode = rollout_episode(env.grammar, actions, Scorer(qed))
        assert episode.smiles == final
        np.testing.assert_array_equal(np.stack(observations[:-1]), episode.states)
        np.testing.assert_allclose(rewards, episode.rewards[:, 0], rtol=0, atol=1e-15)


def test_several_objectives_give_a_signed_scalar_and_the_vector_in_info():
    env = MolEditEnv("qed,sa")
    np.testing.assert_array_equal(env.oracle.weights, [1.0, -1.0])  # sa: lower is better
    actions, rewards, infos, _ = _random_episode(env, np.random.default_rng(2))
    vectors = np.stack([i["rewards"] for i in infos[1:]])  # [T, 2]
    final = ObjectiveSet.parse("qed,sa").score_mol(to_mol(infos[-1]["smiles"]))
    np.testing.assert_allclose(vectors.sum(0), final, atol=1e-9)
    np.testing.assert_allclose(rewards, vectors @ [1.0, -1.0], atol=1e-12)
    weighted = MolEditEnv("qed,sa", weights=[2.0, 0.5])
    weighted.reset()
    _, r, *_ = weighted.step(weighted.grammar.token_to_id["[C]"])
    assert r == pytest.approx(np.array([2.0, 0.5]) @ ObjectiveSet.parse("qed,sa").score_mol(
        Chem.MolFromSmiles("C")))


def test_a_start_fragment_is_kept_and_rewards_start_from_its_score():
    env = MolEditEnv("qed", start="c1ccccc1")
    benzene = Chem.MolFromSmiles("c1ccccc1")
    qed = ObjectiveSet.parse("qed")
    rng = np.random.default_rng(3)
    for _ in range(10):
        obs, info = env.reset()
        start_score = info["scores"][0]
        assert info["smiles"] == "c1ccccc1" and start_score == pytest.approx(
            qed.score_mol(benzene)[0])
        assert obs[5] == len(env.start_actions)  # the "step" feature counts the fragment's
        _, rewards, infos, _ = _random_episode(env, rng)
        mol = to_mol(infos[-1]["smiles"])
        assert mol.HasSubstructMatch(benzene)
        assert sum(rewards) == pytest.approx(qed.score_mol(mol)[0] - start_score, abs=1e-12)


def test_illegal_actions_stop_or_raise():
    env = MolEditEnv("qed")
    env.reset()
    with pytest.raises(RuntimeError):
        MolEditEnv("qed").step(1)  # before reset
    _, r, terminated, truncated, info = env.step(STOP)  # STOP is illegal on the empty molecule
    assert (r, terminated, truncated, info["illegal_action"], info["smiles"]) == (
        0.0, True, False, True, "")
    assert env.illegal_actions == 1
    with pytest.raises(RuntimeError, match="reset"):
        env.step(STOP)  # after the episode ended
    strict = MolEditEnv("qed", illegal_action="raise")
    strict.reset()
    with pytest.raises(IllegalActionError, match="not legal"):
        strict.step(strict.grammar.token_to_id["[Ring1]"])
    with pytest.raises(IllegalActionError, match="out of range"):
        strict.step(999)


def test_truncation_at_max_steps_and_the_token_history():
    env = MolEditEnv("qed", max_steps=4, observation="dict")
    c = env.grammar.token_to_id["[C]"]
    obs, _ = env.reset()
    assert obs["tokens"].tolist() == [env.grammar.num_actions] * 4
    for t in range(4):
        obs, _, terminated, truncated, info = env.step(c)
        assert not terminated and truncated == (t == 3)
    assert obs["tokens"].tolist() == [c] * 4 and info["smiles"] == "CCCC"
    assert obs["features"].shape == env.observation_space["features"].shape


def test_oracle_counts_distinct_molecules_across_a_vector_env():
    oracle = Oracle(ObjectiveSet.parse("qed"))
    vec = gymnasium.vector.SyncVectorEnv(
        [lambda: MolEditEnv(oracle=oracle) for _ in range(3)])
    rng = np.random.default_rng(4)
    _, info = vec.reset(seed=0)
    for _ in range(60):
        actions = [int(rng.choice(np.flatnonzero(m))) for m in info["action_mask"]]
        _, _, _, _, info = vec.step(np.array(actions))
    vec.close()
    smiles = [c.smiles for c in oracle.log]
    assert oracle.calls == len(smiles) == len(set(smiles)) > 10
    assert [c.call for c in oracle.log] == list(range(1, oracle.calls + 1))
    # replaying an episode scores nothing new
    env = MolEditEnv(oracle=oracle)
    actions, *_ = _random_episode(env, rng)
    before = env.oracle_calls
    env.reset()
    for a in actions:
        env.step(a)
    assert env.oracle_calls == before


def test_grammar_sources_and_bad_input(tmp_path):
    default = load_grammar()
    config = json.loads((DEFAULT_GRAMMAR_SOURCE / "config.json").read_text())
    assert default.to_json() == config["metadata"]["grammar"]
    assert MolEditEnv("qed").max_steps == default.max_length + 1
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "grammar.json").write_text(json.dumps(default.to_json()))
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps({"metadata": {
        "grammar": default.to_json()}}))
    for source in (tmp_path / "ds", str(tmp_path / "ckpt"), default):
        assert load_grammar(source).tokens == default.tokens
    with pytest.raises(EnvError, match="not found"):
        MolEditEnv("qed", grammar=tmp_path / "missing")
    with pytest.raises(EnvError, match="unknown score"):
        MolEditEnv("nonsense")
    with pytest.raises(EnvError, match="invalid start"):
        MolEditEnv("qed", start="C.C")
    with pytest.raises(EnvError, match="max_steps"):
        MolEditEnv("qed", start="c1ccccc1", max_steps=3)
    with pytest.raises(EnvError, match="at least one objective"):
        MolEditEnv("none")
    with pytest.raises(EnvError, match="differs"):
        MolEditEnv("logp", oracle=Oracle(ObjectiveSet.parse("qed")))


@pytest.mark.slow  # importing dt.train.prior loads transformers
def test_the_default_grammar_source_is_the_shipped_prior():
    from dt.train.prior import DEFAULT_PRIOR

    assert DEFAULT_GRAMMAR_SOURCE == DEFAULT_PRIOR


def test_a_measured_objective_is_refused():
    from dt.online.env import EnvError, MolEditEnv

    with pytest.raises(EnvError, match="measured objective"):
        MolEditEnv(objective="qed,column=pIC50")


def test_the_terminal_form_pays_the_final_score_at_the_end_and_scores_only_finals():
    env = MolEditEnv("qed", rewards="terminal")
    qed = ObjectiveSet.parse("qed")
    rng = np.random.default_rng(5)
    for _ in range(8):
        _, rewards, infos, _ = _random_episode(env, rng)
        assert rewards[:-1] == [0.0] * (len(rewards) - 1)
        final = qed.score_mol(to_mol(infos[-1]["smiles"]))[0]
        assert rewards[-1] == pytest.approx(final, abs=1e-12)
        assert all(np.isnan(i["scores"][0]) for i in infos[1:-1])  # unscored in between
        assert infos[-1]["scores"][0] == pytest.approx(final, abs=1e-12)
    assert env.oracle_calls <= 8  # one final molecule an episode
    # cut at max_steps: the step that truncates the episode pays
    cut = MolEditEnv("qed", max_steps=3, rewards="terminal")
    cut.reset()
    c = cut.grammar.token_to_id["[C]"]
    out = [cut.step(c) for _ in range(3)]
    assert [o[1] for o in out[:2]] == [0.0, 0.0] and out[2][3]  # truncated
    assert out[2][1] == pytest.approx(qed.score_mol(Chem.MolFromSmiles("CCC"))[0], abs=1e-12)
    with pytest.raises(EnvError, match="rewards"):
        MolEditEnv("qed", rewards="sparse")


class _NanScorer(Scorer):
    """Fails (NaN) on the molecules in ``bad``."""

    def __init__(self, objectives, bad):
        super().__init__(objectives)
        self.bad = set(bad)

    def score_mols(self, mols, keys):
        out = super().score_mols(mols, keys)
        out[[k in self.bad for k in keys]] = np.nan
        return out


def test_a_failed_score_ends_the_episode_there():
    qed = ObjectiveSet.parse("qed")
    env = MolEditEnv(oracle=Oracle(qed, scorer=_NanScorer(qed, {"CC"})))
    c = env.grammar.token_to_id["[C]"]
    env.reset()
    _, r, terminated, _, info = env.step(c)
    assert not terminated and info["ended"] is None and r > 0
    _, r, terminated, truncated, info = env.step(c)  # CC: its score fails
    assert terminated and not truncated and info["ended"] == "objective is NaN"
    assert r == 0.0 and np.isnan(info["rewards"][0]) and np.isnan(info["scores"][0])
    with pytest.raises(RuntimeError):
        env.step(c)  # the episode has ended
    fragment = MolEditEnv(oracle=Oracle(qed, scorer=_NanScorer(qed, {"CC"})), start="CC")
    with pytest.raises(EnvError, match="cannot be scored"):
        fragment.reset()
