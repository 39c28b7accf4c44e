"""The MinMax-kernel surrogate: the kernel by known answers and against a brute-force count
comparison, the fit (interpolation, the sample cap, seeds), the files and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rdkit import Chem
from rdkit.Chem import Descriptors, rdFingerprintGenerator

from dt.surrogates import kernel
from dt.surrogates.kernel import (COUNT_CAP, Counts, KernelConfig, KernelError, KernelSurrogate, featurize,
                       fit_kernel, minmax_kernel)
from dt.mdp.proxy import ProxyError

SMILES = ["CCO", "CCCO", "c1ccccc1", "c1ccccc1O", "CC(=O)Nc1ccc(O)cc1", "CCN(CC)CC",
          "O=C(O)c1ccccc1O", "CC(C)Cc1ccc(C(C)C(=O)O)cc1", "C1CCCCC1", "CCOC(=O)C",
          "Nc1ccccc1", "CC(C)O", "OCCO", "c1ccncc1", "CC#N", "ClCCl", "CCCCCC", "CC(=O)O",
          "c1ccc2ccccc2c1", "OC1CCCCC1", "CCOCC", "NCCO", "CCS", "c1ccsc1", "CC=O", "COc1ccccc1"]


def _counts(rows: list[dict[int, int]]) -> Counts:
    bits = [np.array(sorted(r), np.int32) for r in rows]
    return Counts(np.concatenate([[0], np.cumsum([len(b) for b in bits])]).astype(np.int64),
                  np.concatenate(bits).astype(np.int32) if rows else np.zeros(0, np.int32),
                  np.concatenate([[r[i] for i in sorted(r)] for r in rows]).astype(np.uint8),
                  np.array([bool(r) for r in rows]))


def test_minmax_known_answers():
    a = _counts([{0: 2, 5: 1}, {}])
    b = _counts([{0: 1, 5: 1, 7: 3}, {0: 2, 5: 1}, {9: 4}])
    k = minmax_kernel(a, b).numpy()
    # min: 1 + 1 = 2; max: 2 + 1 + 3 = 6
    assert k[0].tolist() == pytest.approx([1 / 3, 1.0, 0.0])
    assert k[1].tolist() == [0.0, 0.0, 0.0]  # no bits: similar to nothing
    assert np.allclose(minmax_kernel(b, a).numpy(), k.T)  # the sparse side does not matter


def test_minmax_matches_a_brute_force_count_comparison():
    gen = rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)
    dense = np.minimum(np.array([gen.GetCountFingerprintAsNumPy(Chem.MolFromSmiles(s))
                                 for s in SMILES], np.float64), COUNT_CAP)  # [N, 2048]
    want = (np.minimum(dense[:, None], dense[None]).sum(-1)
            / np.maximum(dense[:, None], dense[None]).sum(-1))
    counts = featurize(SMILES).counts
    got = minmax_kernel(counts, counts, chunk=7).numpy()  # several chunks
    assert np.allclose(got, want, atol=1e-6)
    assert np.allclose(np.diag(got), 1.0)


def test_counts_mark_bad_smiles_and_take_reorders():
    counts = featurize(["CCO", "", "not a smiles", "c1ccccc1"]).counts
    assert counts.ok.tolist() == [True, False, False, True]
    assert counts.sizes[1] == counts.sizes[2] == 0
    k = minmax_kernel(counts.take(np.array([3, 0])), counts).numpy()  # [2, 4]
    assert k[0, 3] == pytest.approx(1.0) and k[1, 0] == pytest.approx(1.0)  # the rows moved
    assert (k[:, 1:3] == 0).all() and k[0, 0] == k[1, 3] < 1


def _logp(smiles):
    return np.array([[Descriptors.MolLogP(Chem.MolFromSmiles(s))] for s in smiles])


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_fit_interpolates_its_training_molecules_and_scores_validation(weight):
    train, val = featurize(SMILES[:20]), featurize(SMILES[20:])
    s = fit_kernel(train, _logp(SMILES[:20]), ["logp"], val, _logp(SMILES[20:]),
                   KernelConfig(ridge=1e-4, descriptor_weight=weight))
    assert (s.linear is None) == (weight == 0)
    # a tiny ridge: the training molecules' own values come back. With the linear part they
    # do for the features they were fitted with, each left out of its own fragment counts;
    # asked again as SMILES, a training molecule is counted in its own frequencies
    k = minmax_kernel(s.train, s.train) @ s.alpha  # [20, 1]
    if weight:
        k += s.train_linear @ (s.train_linear.T @ s.alpha)
    fitted = k[:, 0].double().numpy() * s.std[0] + s.mean[0]
    assert fitted == pytest.approx(_logp(SMILES[:20])[:, 0], abs=1e-2)
    if not weight:
        assert s.predict(SMILES[:20])[0][:, 0] == pytest.approx(fitted, abs=1e-5)
    assert s.validation["molecules"] == 6 and set(s.validation["r2"]) == {"logp"}
    pred, spread = s.predict(["CCO", "garbage"])
    assert np.isfinite(pred[0, 0]) and np.isnan(pred[1, 0]) and np.isnan(spread[1]).all()
    assert 0 <= spread[0, 0] < s.std[0]


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_prediction_and_spread_are_the_gaussian_process_posterior(monkeypatch, weight):
    train_smiles = SMILES[:20]
    fit = lambda: fit_kernel(featurize(train_smiles), _logp(train_smiles), ["logp"],
                             featurize(SMILES[20:]), _logp(SMILES[20:]),
                             KernelConfig(ridge=0.03, descriptor_weight=weight))
    s = fit()
    query = SMILES[:3] + ["CCCCCCCCCCCCCCCCCCCCBr", "C1CC2CCC1C2", "garbage"]
    pred, spread = s.predict(query)
    # known answers in float64, all 20 molecules: mean = k^T (K + λI)^-1 z, sd = training sd
    # sqrt(k(x, x) - k^T (K + λI)^-1 k), K the whole kernel (MinMax + the linear part). The
    # training molecules' linear features leave each out of its own fragment counts, so the
    # training kernel is built from the stored features, not from the SMILES again.
    gram = minmax_kernel(s.train, s.train).double().numpy()
    if weight:
        u = s.train_linear.double().numpy()
        gram += u @ u.T
        assert u.shape == (20, len(kernel.DESCRIPTORS))
    gram += 0.03 * np.eye(20)
    fq = featurize(query[:5])
    k = minmax_kernel(fq.counts, s.train).double().numpy()  # [5, 20]
    prior = np.ones(5)
    if weight:
        uq = s.linear.features(fq.skeletons).double().numpy()  # [5, D]
        k += uq @ u.T
        prior += (uq ** 2).sum(1)
    z = (_logp(train_smiles)[:, 0] - s.mean[0]) / s.std[0]
    assert pred[:5, 0] == pytest.approx(k @ np.linalg.solve(gram, z) * s.std[0] + s.mean[0],
                                        abs=1e-3)
    var = prior - np.einsum("ij,ij->i", k, np.linalg.solve(gram, k.T).T)
    assert spread[:5, 0] == pytest.approx(s.std[0] * np.sqrt(var), abs=1e-3 * s.std[0])
    assert np.isnan(spread[5, 0]) and np.isnan(pred[5, 0])
    assert spread[:3, 0].max() < 0.3 * s.std[0] < spread[3, 0]  # a training molecule vs none like it
    assert s.predict_molecules(featurize(query)) == pytest.approx(pred, nan_ok=True)
    # conditioned on fewer molecules the spread can only widen: an upper bound
    monkeypatch.setattr(kernel, "SPREAD_MOLECULES", 5)
    _, wider = fit().predict(query)
    assert (wider[:5, 0] >= spread[:5, 0] - 1e-5).all() and (wider[:5, 0] > spread[:5, 0]).any()


def test_the_descriptors_reach_what_the_fingerprint_does_not():
    # The value is the share of a molecule's environments that no other training molecule
    # has: a pure descriptor function, which the linear part can fit and MinMax alone cannot
    # extrapolate to a molecule made only of foreign environments.
    train = SMILES[:20]
    y = featurize(train)
    from dt.surrogates.descriptors import FragmentTable, describe
    unseen = describe(y.skeletons, FragmentTable.count(y.skeletons), leave_out=True)[:, 1:2]
    errors = {}
    for weight in (0.0, 1.0):
        s = fit_kernel(featurize(train), unseen, ["unseen"], featurize(SMILES[20:]),
                       np.zeros((6, 1)), KernelConfig(descriptor_weight=weight))
        pred = s.predict(["FC(F)(F)S(F)(F)(F)(F)F"])[0][0, 0]  # nothing like it in training
        errors[weight] = abs(pred - 1.0)
    assert errors[1.0] < 0.5 * errors[0.0]


def test_fit_samples_at_most_max_molecules_by_seed(monkeypatch):
    monkeypatch.setattr(kernel, "MAX_MOLECULES", 12)
    train, val = featurize(SMILES[:20]), featurize(SMILES[20:])
    y, vy = _logp(SMILES[:20]), _logp(SMILES[20:])
    a = fit_kernel(train, y, ["logp"], val, vy)
    b = fit_kernel(train, y, ["logp"], val, vy)
    c = fit_kernel(train, y, ["logp"], val, vy, KernelConfig(seed=1))
    assert a.info["training_molecules"] == len(a.train) == 12
    assert np.array_equal(a.alpha.numpy(), b.alpha.numpy())  # the same seed, the same fit
    assert not np.array_equal(a.train.indptr, c.train.indptr)  # another seed, another sample


def test_fit_refuses_too_little_or_non_finite_data():
    val = featurize(SMILES[20:])
    with pytest.raises(KernelError, match="at least 20 training"):
        fit_kernel(featurize(SMILES[:5]), _logp(SMILES[:5]), ["logp"], val,
                   _logp(SMILES[20:]))
    y = _logp(SMILES[:20])
    y[3] = np.nan
    with pytest.raises(KernelError, match="not finite"):
        fit_kernel(featurize(SMILES[:20]), y, ["logp"], val, _logp(SMILES[20:]))
    with pytest.raises(KernelError, match="descriptor_weight"):
        fit_kernel(featurize(SMILES[:20]), _logp(SMILES[:20]), ["logp"], val, _logp(SMILES[20:]),
                   KernelConfig(descriptor_weight=-1))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    s = fit_kernel(featurize(SMILES[:20]), _logp(SMILES[:20]), ["logp"],
                   featurize(SMILES[20:]), _logp(SMILES[20:]))
    d = tmp_path_factory.mktemp("kernel") / "surrogate"
    s.save(d)
    return s, d


def test_files_round_trip(saved):
    s, d = saved
    again = KernelSurrogate.load(d)
    assert again.names == ["logp"] and again.info["validation"] == s.validation
    assert np.array_equal(again.predict(SMILES)[0], s.predict(SMILES)[0])
    assert np.array_equal(again.predict(SMILES)[1], s.predict(SMILES)[1])
    config = json.loads((d / kernel.CONFIG).read_text())
    assert config["model"] == "minmax_plus_linear_descriptor_kernel_ridge"
    assert config["fit"]["ridge"] == 0.03 and config["version"] == 2
    assert config["descriptors"]["names"] == list(kernel.DESCRIPTORS)


def test_a_surrogate_of_an_older_format_is_an_outdated_error(saved, tmp_path):
    import shutil

    _, d = saved
    copy = tmp_path / "surrogate"
    shutil.copytree(d, copy)
    config = json.loads((copy / kernel.CONFIG).read_text())
    (copy / kernel.CONFIG).write_text(json.dumps({**config, "version": 1}))
    with pytest.raises(kernel.OutdatedSurrogate, match="older molDT \\(format 1\\)") as err:
        KernelSurrogate.load(copy)
    assert err.value.version == 1 and "\n" not in str(err.value)


def test_a_minmax_only_surrogate_of_the_current_format_loads(tmp_path):
    y = _logp(SMILES[:20])
    s = kernel.fit_kernel(kernel.featurize(SMILES[:20]), y, ["logp"],
                          kernel.featurize(SMILES[:20]), y,
                          kernel.KernelConfig(descriptor_weight=0))
    again = KernelSurrogate.load(s.save(tmp_path / "surrogate"))
    assert again.linear is None
    assert np.array_equal(again.predict(SMILES)[0], s.predict(SMILES)[0])


@pytest.mark.parametrize("damage, message", [
    ("missing", "lacks surrogate.safetensors"),
    ("garbage", "corrupted"),
    ("format", "not a molDT kernel surrogate"),
    ("version", "version 99"),
    ("descriptors", "descriptors"),
])
def test_damaged_files_are_one_line_errors(saved, tmp_path, damage, message):
    import shutil

    _, d = saved
    copy = tmp_path / "surrogate"
    shutil.copytree(d, copy)
    config = json.loads((copy / kernel.CONFIG).read_text())
    if damage == "missing":
        (copy / kernel.WEIGHTS).unlink()
    elif damage == "garbage":
        (copy / kernel.WEIGHTS).write_bytes(b"garbage")
    else:
        if damage == "format":
            config.update(format="other")
        elif damage == "version":
            config.update(version=99)
        else:
            config["descriptors"]["names"] = ["heavy_atoms"]
        (copy / kernel.CONFIG).write_text(json.dumps(config))
    with pytest.raises(ProxyError, match=message) as err:
        KernelSurrogate.load(copy)
    assert "\n" not in str(err.value)
