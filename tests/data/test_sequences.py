"""Sequences: returns-to-go, windows, scaling, the collator."""

from __future__ import annotations

import datasets
import numpy as np
import pytest
import torch

from dt.data.dataset import Episodes, load_meta
from dt.data.sequences import IGNORE_INDEX, SequenceSpec, TrajectoryCollator, TrajectoryWindows, make_spec


@pytest.fixture(scope="module")
def episodes(tiny_dataset) -> Episodes:
    return Episodes.from_arrow(datasets.load_dataset(str(tiny_dataset))["train"].data.table, 1)


def test_episodes_read_column_wise_match_rows(tiny_dataset, episodes):
    rows = datasets.load_dataset(str(tiny_dataset))["train"]
    for i in (0, len(rows) - 1):
        a, b = episodes.offsets[i], episodes.offsets[i + 1]
        assert episodes.actions[a:b].tolist() == rows[i]["actions"]
        assert np.allclose(episodes.states[a:b], np.array(rows[i]["states"]))
        assert np.allclose(episodes.rewards[a:b, 0], rows[i]["rewards"])


def test_returns_to_go_start_at_the_final_score_and_end_at_zero(episodes):
    for i in range(len(episodes)):
        rtg = episodes.returns_to_go(i)
        assert rtg[0, 0] == pytest.approx(episodes.returns[i, 0], abs=1e-5)
        assert rtg[-1, 0] == pytest.approx(0.0, abs=1e-6)  # only STOP is left, reward 0
        r = episodes.rewards[episodes.offsets[i]:episodes.offsets[i + 1], 0]
        assert np.allclose(rtg[:-1, 0] - rtg[1:, 0], r[:-1], atol=1e-5)


def test_windows_cover_long_episodes(tiny_dataset, episodes):
    meta = load_meta(tiny_dataset)
    spec = make_spec(episodes, meta.features, context_steps=7)
    ds = TrajectoryWindows(episodes, spec)
    n0 = int(episodes.lengths[0])
    first = [j for j, (i, _) in enumerate(ds.index) if i == 0]
    starts = [int(ds.index[j][1]) for j in first]
    assert starts[0] == 0 and starts[-1] == n0 - 7  # the last window ends at the episode end
    item = ds[first[-1]]
    assert item["actions"].shape == (7,) and item["actions"][-1] == 0  # ends with STOP
    assert item["timesteps"].tolist() == list(range(n0 - 7, n0))
    assert item["returns_to_go"].shape == (7, 1)
    assert item["states"].shape == (7, meta.features["dim"])
    whole = TrajectoryWindows(episodes, make_spec(episodes, meta.features, context_steps=64))
    assert len(whole) == len(episodes)


def test_scaling_and_normalisation_in_one_place(episodes, tiny_dataset):
    spec = make_spec(episodes, load_meta(tiny_dataset).features, 64, center=True)
    assert spec.return_scale[0] == pytest.approx(episodes.returns[:, 0].std(), rel=1e-5)
    assert spec.return_shift[0] == pytest.approx(episodes.returns[:, 0].mean(), rel=1e-5)
    x = np.array([[2.0]])
    want = (2.0 - spec.return_shift[0]) / spec.return_scale[0]
    assert np.allclose(spec.scale_returns(x), want)
    assert torch.allclose(spec.scale_returns(torch.tensor(x)),
                          torch.tensor(want, dtype=torch.float64))
    # the final returns come out centred, with unit spread
    z = spec.scale_returns(episodes.returns)
    assert abs(z.mean()) < 1e-4 and z.std() == pytest.approx(1.0, rel=1e-4)
    # uncentred (models saved before the shift, or --center_returns false): scaled only
    plain = make_spec(episodes, load_meta(tiny_dataset).features, 64)
    assert plain.return_shift is None
    assert np.allclose(plain.scale_returns(x), 2.0 / plain.return_scale[0])
    old = spec.to_json()
    del old["return_shift"]
    assert SequenceSpec.from_json(old).return_shift is None
    z = spec.normalize_states(episodes.states)
    assert np.abs(z).max() <= spec.state_clip
    assert SequenceSpec.from_json(spec.to_json()) == spec


def test_collator_pads_right_and_ignores_padding():
    items = []
    for n in (3, 5):
        a = torch.arange(n)
        items.append({"returns_to_go": torch.ones(n, 2), "states": torch.ones(n, 4),
                      "actions": a, "timesteps": a, "labels": a.clone()})
    batch = TrajectoryCollator()(items)
    assert batch["states"].shape == (2, 5, 4) and batch["returns_to_go"].shape == (2, 5, 2)
    assert batch["attention_mask"].tolist() == [[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]]
    assert batch["labels"][0].tolist() == [0, 1, 2, IGNORE_INDEX, IGNORE_INDEX]


def test_top_fraction_and_unconditioned_spec(episodes, tiny_dataset):
    top = episodes.top_fraction(0.25)
    assert len(top) == round(0.25 * len(episodes))
    assert top.returns[:, 0].min() >= np.sort(episodes.returns[:, 0])[-len(top)] - 1e-9
    i = 0
    j = episodes.smiles.index(top.smiles[i])
    assert np.array_equal(top.actions[top.offsets[i]:top.offsets[i + 1]],
                          episodes.actions[episodes.offsets[j]:episodes.offsets[j + 1]])
    spec = make_spec(episodes, load_meta(tiny_dataset).features, 64, condition=False)
    assert not spec.scale_returns(np.ones((3, 1))).any()


def test_top_fraction_respects_lower_is_better():
    from dt.mdp.objectives import ObjectiveSet

    def episodes(returns):
        n = len(returns)
        return Episodes(np.zeros(n, dtype=np.int64), np.zeros((n, 1), np.float32),
                        np.zeros((n, 2), np.float32), np.arange(n + 1),
                        [str(i) for i in range(n)], np.asarray(returns, np.float32))

    def top(ep, names, fraction):
        return [int(x) for x in ep.top_fraction(fraction, ObjectiveSet.parse(names).signs()).smiles]

    one = episodes(np.arange(20.0)[:, None])
    assert top(one, "qed", 0.1) == [18, 19]
    assert top(one, "sa", 0.1) == [0, 1]  # lower SA is the better molecule
    assert [int(x) for x in one.top_fraction(0.1).smiles] == [18, 19]  # default: all higher
    both = episodes(np.c_[np.arange(20.0), np.arange(20.0)])  # high logp and high sa cancel
    assert top(both, "logp,sa", 0.25) == [0, 1, 2, 3, 4]  # all tie: the first five, in order
    with_nan = episodes(np.r_[np.arange(19.0), np.nan][:, None])
    assert top(with_nan, "qed", 0.1) == [17, 18]  # a NaN return ranks last
