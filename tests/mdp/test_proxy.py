"""Learned proxies (dt/mdp/proxy.py, build_dataset.py --proxy): a known answer, the file format
(round trip, nothing executed on load, corruption), the domain flag, dense rewards that
telescope to the measured value, bad input, and the scripts end to end."""

from __future__ import annotations

import csv
import json
import pickle
import subprocess
import sys
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
from rdkit import Chem
from rdkit.Chem import Crippen

from dt.data.corpus import DEFAULT_CORPUS, BuildError, read_smiles
from dt.mdp.proxy import (CONFIG, DOMAIN_THRESHOLD, WEIGHTS, FitConfig, Proxy, ProxyError,
                      fit_proxy, smiles_fingerprints)

ROOT = Path(__file__).resolve().parents[2]


def _smiles(n: int, skip: int = 0) -> list[str]:
    return list(islice(read_smiles(DEFAULT_CORPUS), skip, skip + n))


def _logp(smiles: list[str]) -> np.ndarray:
    return np.array([[Crippen.MolLogP(Chem.MolFromSmiles(s))] for s in smiles])


@pytest.fixture(scope="module")
def fitted() -> tuple[Proxy, list[str], list[str]]:
    """A proxy of Crippen logP fitted on 400 corpus molecules; 150 others held out."""
    train, held = _smiles(400), _smiles(150, skip=400)
    fps, _ = smiles_fingerprints(train)
    val_fps, _ = smiles_fingerprints(held)
    proxy = fit_proxy(fps, _logp(train), ["clogp"], val_fps, _logp(held), FitConfig(members=3))
    return proxy, train, held


def test_known_answer_logp_is_learned_on_held_out_molecules(fitted):
    proxy, _, held = fitted
    pred, spread = proxy.predict(held)
    assert pred.shape == spread.shape == (150, 1)
    y = _logp(held)
    r2 = 1 - ((y - pred) ** 2).sum() / ((y - y.mean()) ** 2).sum()
    assert r2 > 0.4, r2  # measured: 0.52 (400 molecules; 0.69 with 5,000, docs/proxy.md)
    assert proxy.validation["r2"]["clogp"] == pytest.approx(r2, abs=1e-3)
    assert proxy.validation["mae"]["clogp"] == pytest.approx(np.abs(y - pred).mean(), abs=1e-3)
    assert (spread > 0).all()  # the bootstrap members disagree a little
    blank, _ = proxy.predict(["", "not a smiles"])
    assert np.isnan(blank).all()


def test_same_seed_same_proxy_other_seed_other_members():
    smis = _smiles(60)
    fps, _ = smiles_fingerprints(smis)
    y = _logp(smis)
    a, b, c = (fit_proxy(fps[:40], y[:40], ["clogp"], fps[40:], y[40:], FitConfig(seed=s))
               for s in (0, 0, 1))
    np.testing.assert_array_equal(a.weight.numpy(), b.weight.numpy())
    assert not np.array_equal(a.weight.numpy(), c.weight.numpy())


def test_round_trip_through_the_files_gives_the_same_predictions(fitted, tmp_path):
    proxy, train, held = fitted
    proxy.save(tmp_path / "p")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [CONFIG, WEIGHTS]
    again = Proxy.load(tmp_path / "p")
    for a, b in zip(proxy.predict(held), again.predict(held)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(proxy.similarity(held), again.similarity(held))
    assert again.names == ["clogp"] and again.validation == proxy.validation
    config = json.loads((tmp_path / "p" / CONFIG).read_text())
    assert config["format"] == "moldt-proxy" and config["domain"]["training_molecules"] == 400


def test_loading_executes_no_code(fitted, tmp_path, monkeypatch):
    proxy, _, held = fitted
    proxy.save(tmp_path / "p")
    import torch

    def refuse(*a, **k):
        raise AssertionError("a proxy must load without unpickling anything")
    for mod, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"),
                      (torch, "load")):
        monkeypatch.setattr(mod, name, refuse)
    again = Proxy.load(tmp_path / "p")
    np.testing.assert_array_equal(again.predict(held)[0], proxy.predict(held)[0])
    # the weights file is safetensors: an 8-byte header length, then a JSON header
    raw = (tmp_path / "p" / WEIGHTS).read_bytes()
    header = json.loads(raw[8:8 + int.from_bytes(raw[:8], "little")])
    assert set(header) - {"__metadata__"} == {"weight", "bias", "train_bits"}


@pytest.mark.parametrize("damage, message", [
    ("flip", "is corrupted: its digest differs"),
    ("truncate_json", "cannot read"),
    ("pickle", "is corrupted"),
    ("missing", "lacks proxy.safetensors"),
])
def test_a_corrupt_proxy_is_a_one_line_error(fitted, tmp_path, damage, message):
    proxy, _, _ = fitted
    d = proxy.save(tmp_path / "p")
    weights, config = d / WEIGHTS, d / CONFIG
    if damage == "flip":
        raw = bytearray(weights.read_bytes())
        raw[-3] ^= 0xFF
        weights.write_bytes(bytes(raw))
    elif damage == "truncate_json":
        config.write_text(config.read_text()[:40])
    elif damage == "pickle":
        weights.write_bytes(pickle.dumps({"weight": 1}))
    else:
        weights.unlink()
    with pytest.raises(ProxyError, match=message) as err:
        Proxy.load(d)
    assert "\n" not in str(err.value)


def test_a_far_away_molecule_is_outside_the_domain(fitted):
    proxy, train, _ = fitted
    far = ["FC(F)(F)C(F)(F)C(F)(F)C(F)(F)F", "[Si]([Si])([Si])[Si]"]
    sim = proxy.similarity([train[0], *far])
    assert sim[0] == pytest.approx(1.0) and (sim[1:] < DOMAIN_THRESHOLD).all()
    assert proxy.in_domain([train[0], *far, ""]).tolist() == [True, False, False, False]


def test_too_little_data_is_refused():
    smis = _smiles(30)
    fps, _ = smiles_fingerprints(smis)
    y = _logp(smis)
    with pytest.raises(ProxyError, match="at least 20 training molecules"):
        fit_proxy(fps[:10], y[:10], ["clogp"], fps[10:], y[10:])
    with pytest.raises(ProxyError, match="at least 5 validation molecules"):
        fit_proxy(fps[:27], y[:27], ["clogp"], fps[27:], y[27:])


# -- the build ----------------------------------------------------------------------------------


def _write_csv(path: Path, smiles: list[str]) -> dict[str, float]:
    """A CSV of ``smiles`` with a measured column clogp (Crippen logP, 3 decimals)."""
    values = {s: round(float(v), 3) for s, v in zip(smiles, _logp(smiles)[:, 0])}
    path.write_text("smiles,clogp\n" + "".join(f"{s},{v}\n" for s, v in values.items()))
    return values


@pytest.fixture(scope="module")
def proxy_build(tmp_path_factory):
    """build_dataset --proxy on 40 corpus molecules with objective column=clogp,qed and no
    validation split (so the proxy is scored on held-out training molecules)."""
    from dt.chem.molecules import canonical_smiles
    from dt.data.builder import BuildConfig, build_dataset

    tmp = tmp_path_factory.mktemp("proxy")
    values = _write_csv(tmp / "m.csv", _smiles(40))
    summary = build_dataset(BuildConfig(input=str(tmp / "m.csv"), out=str(tmp / "ds"),
                                        objective="column=clogp,qed", proxy=True,
                                        val_fraction=0.0, workers=1, progress=False,
                                        rewards="dense"))
    return tmp / "ds", summary, {canonical_smiles(s): v for s, v in values.items()}


@pytest.mark.slow
def test_a_proxy_build_has_dense_measured_rewards_that_sum_to_the_value(proxy_build):
    from dt.data.dataset import load_meta, load_trajectories

    out, summary, values = proxy_build
    proxy = Proxy.load(out / "proxy")
    data = load_trajectories(str(out)).train
    col = load_meta(out).features["names"].index("obj_clogp")
    dense = 0
    for i in range(len(data)):
        lo, hi = data.offsets[i], data.offsets[i + 1]
        r = data.rewards[lo:hi, 0]
        value = values[data.smiles[i]]
        dense += int((r[:-1] != 0).sum() > 3)
        assert r.sum() == pytest.approx(value, abs=1e-4)  # telescopes to the measured value
        assert data.returns[i, 0] == pytest.approx(value)
        assert data.returns_to_go(i)[0, 0] == pytest.approx(value, abs=1e-4)
        # the state feature is p(s_t): 0 for the empty molecule; at STOP, the final molecule's
        feature = data.states[lo:hi, col]
        assert feature[0] == 0
        final = proxy.predict([data.smiles[i]])[0][0, 0]
        assert feature[-1] == pytest.approx(final, abs=1e-4)
        assert r[-1] == pytest.approx(value - final, abs=1e-4)  # STOP: value - p(s_T)
    assert dense == len(data)
    v = summary.proxy["validation"]
    assert v["molecules"] == 5 and "held out" in v["source"]
    card = (out / "README.md").read_text()
    assert "## Learned proxy" in card
    assert f"| clogp | {v['r2']['clogp']} | {v['mae']['clogp']} |" in card


def test_proxy_without_a_measured_objective_or_enough_molecules_is_refused(tmp_path):
    from dt.data.builder import BuildConfig, build_dataset

    _write_csv(tmp_path / "m.csv", _smiles(12))
    with pytest.raises(BuildError, match="--proxy learns measured objectives"):
        build_dataset(BuildConfig(out=str(tmp_path / "a"), objective="qed", proxy=True,
                                  progress=False))
    with pytest.raises(BuildError, match="at least 20 training molecules"):
        build_dataset(BuildConfig(input=str(tmp_path / "m.csv"), out=str(tmp_path / "b"),
                                  objective="column=clogp", proxy=True, workers=1,
                                  progress=False))
    assert not (tmp_path / "b").exists()
    r = subprocess.run([sys.executable, str(ROOT / "data/build_dataset.py"), "--objective", "qed",
                        "--proxy", "--out", str(tmp_path / "c")], capture_output=True,
                       text=True, cwd=ROOT)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "--proxy learns measured" in lines[0]


@pytest.mark.slow
def test_scripts_end_to_end_build_train_generate_with_a_proxy(tmp_path):
    smis = _smiles(60)
    _write_csv(tmp_path / "m.csv", smis)

    def run(script: str, *args: str) -> subprocess.CompletedProcess:
        r = subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True,
                           text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
        return r
    run("data/build_dataset.py", "--input", str(tmp_path / "m.csv"), "--objective",
        "column=clogp", "--proxy", "--out", str(tmp_path / "ds"), "--workers", "1",
        "--val_fraction", "0.2", "--no_progress")
    run("train.py", "--dataset", str(tmp_path / "ds"), "--output_dir", str(tmp_path / "model"),
        "--max_steps", "4", "--hidden_size", "32", "--n_layer", "1", "--n_head", "2",
        "--init_from", "none", "--calibrate_rollouts", "0", "--report_to", "none",
        "--disable_tqdm", "true")
    assert sorted(p.name for p in (tmp_path / "model" / "proxy").iterdir()) == [CONFIG, WEIGHTS]
    r = run("generate.py", "--model", str(tmp_path / "model"), "--target", "3.0", "--num", "6",
            "--max_steps", "25", "--workers", "0", "--out", str(tmp_path / "hits.csv"))
    rows = list(csv.DictReader(open(tmp_path / "hits.csv")))
    assert len(rows) == 6
    for row in rows:
        assert row["clogp"] == "" and row["unmeasured"] == "clogp"
        if row["smiles"]:
            assert float(row["clogp_predicted_sd"]) >= 0
            float(row["clogp_predicted"])
            assert row["clogp_in_domain"] in ("True", "False")
        assert not any(k.startswith("surrogate_clogp") for k in row)  # one prediction only
    assert "clogp: unmeasured" in r.stdout and "in the proxy's domain" in r.stdout


@pytest.mark.slow
def test_generation_decrements_the_return_to_go_by_the_predicted_change(proxy_build, tmp_path):
    from tests.conftest import _train_tiny
    from dt.generate.policy import Policy, SamplingError
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer

    out, _, _ = proxy_build
    model = _train_tiny(out, tmp_path / "model", init_from="none", return_dropout=0.0)
    policy = Policy.load(model)
    assert policy.proxy is not None and policy.proxy.names == ["clogp"]
    target = np.array([3.0, 0.8])
    with Scorer(policy.objectives) as scorer:
        res = rollout(policy, np.tile(target, (5, 1)), GenerationConfig(seed=1, max_steps=30),
                      scorer)
    for r in res:
        final = policy.proxy.predict([r.smiles])[0][0, 0] if r.smiles else 0.0
        assert np.isnan(r.achieved[0])  # still unmeasured
        assert r.final_rtg[0] == pytest.approx(3.0 - final, abs=1e-4)  # R̂ -= proxy's change
        assert r.final_rtg[1] == pytest.approx(0.8 - r.achieved[1], abs=1e-9)
    (model / "proxy" / CONFIG).write_text("{")
    with pytest.raises(SamplingError, match="cannot read"):
        Policy.load(model)
