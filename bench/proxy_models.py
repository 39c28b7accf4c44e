#!/usr/bin/env python
"""The comparison that chose the learned proxy's model and the surrogate's (docs/surrogate.md).

    python bench/proxy_models.py --input ../shared/data/moses_test.csv.gz \
        --n_train 1000 5000 --n_val 2000
    python bench/proxy_models.py --input ../shared/data/moses_test.csv.gz \
        --n_train 2000 9500 --n_val 2000 --solvers

Ridge regressions (three penalties), Tanimoto kNN, the chosen bootstrap ridge ensemble
(``dt.mdp.proxy.fit_proxy``), an MLP ensemble, and kernel ridge with the Tanimoto kernel on bit
fingerprints and with the MinMax kernel on count fingerprints (``dt.surrogates.kernel``, the surrogate
screen's model, with and without its descriptors' linear part), on Morgan fingerprints of a
seeded sample of the corpus, with noisy stand-in assay values: Crippen logP, 10 x QED, 2 x
the SA score, and 10 x the atom-pair Tanimoto similarity to celecoxib (a property that is no
sum of atom contributions), each with Gaussian noise of sd 0.3. Prints one JSON row per
model: held-out R², MAE, Spearman, fit seconds.

``--solvers`` instead compares solvers of the surrogate's one kernel ridge (MinMax plus the
descriptors' linear part, λ 0.03) on the same float32 kernel matrix: molDT's
(``dt.surrogates.kernel.solve_dual``), scikit-learn's ``KernelRidge(kernel="precomputed")``
and ``GaussianProcessRegressor`` (with a kernel that looks the precomputed matrix up), and
SciPy's ``cho_factor`` / ``cho_solve``: held-out metrics, seconds, peak NumPy memory, and
the largest difference from molDT's predictions and spreads (needs scikit-learn).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from dt.chem.molecules import quiet_rdkit, to_mol  # noqa: E402
from dt.surrogates.kernel import (SPREAD_MOLECULES, KernelConfig, KernelSurrogate, LinearPart,  # noqa: E402
                                  featurize, fit_kernel, minmax_kernel, solve_dual)
from dt.chem.scores import score_mol  # noqa: E402
from dt.mdp.proxy import FP_BITS, FitConfig, fingerprints, fit_proxy, metrics  # noqa: E402
from dt.utils.cli import bar_options  # noqa: E402

CELECOXIB = "Cc1ccc(-c2cc(C(F)(F)F)nn2-c2ccc(S(N)(=O)=O)cc2)cc1"


def _fit_mlp_ensemble(fps: np.ndarray, z: np.ndarray, members: int = 5, hidden: int = 256,
                      epochs: int = 40, seed: int = 0) -> tuple[np.ndarray, ...]:
    """The comparison's MLP ensemble (2048 -> H -> ReLU -> M per member), E members trained
    together (their parameters are disjoint, so this is E
    independent fits). A fingerprint has ~40 of its 2048 bits on, so the first layer is an
    ``embedding_bag`` sum over the on bits' rows of w1 (all members at once), not a dense
    matmul. Each member weights every sample of a minibatch by its own Poisson(1) draw (the
    online bootstrap), so the members see different resamples of the data. ``z`` [N, M] are
    standardised targets. Returns w1 [E, D, H], b1 [E, H], w2 [E, H, M], b2 [E, M]."""
    import torch.nn.functional as F

    n, m = z.shape
    e, h, d = members, hidden, FP_BITS
    on = [np.flatnonzero(row) for row in fps]  # the on bits of each molecule
    t = torch.from_numpy(z.astype(np.float32))  # [N, M]
    gen = torch.Generator().manual_seed(seed)
    # PyTorch's Linear initialisation (uniform in ±1/sqrt(fan_in)), drawn from the seeded
    # generator so that the global RNG is neither used nor disturbed
    w1 = ((torch.rand(d, e * h, generator=gen) * 2 - 1) / math.sqrt(d)).requires_grad_()
    b1 = ((torch.rand(e * h, generator=gen) * 2 - 1) / math.sqrt(d)).requires_grad_()
    w2 = ((torch.rand(e, h, m, generator=gen) * 2 - 1) / math.sqrt(h)).requires_grad_()
    b2 = ((torch.rand(e, m, generator=gen) * 2 - 1) / math.sqrt(h)).requires_grad_()
    params = [w1, b1, w2, b2]
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-5)
    bs = min(64, n)
    for _ in range(epochs * math.ceil(n / bs)):
        idx = torch.randint(n, (bs,), generator=gen).numpy()  # [B]
        bits = [on[i] for i in idx]
        flat = torch.from_numpy(np.concatenate(bits).astype(np.int64))
        offsets = torch.from_numpy(np.cumsum([0] + [len(b) for b in bits[:-1]]))
        pre = F.embedding_bag(flat, w1, offsets, mode="sum") + b1  # [B, E * H]
        hid = torch.relu(pre.view(bs, e, h)).transpose(0, 1)  # [E, B, H]
        out = torch.baddbmm(b2[:, None, :], hid, w2)  # [E, B, M]
        weight = torch.poisson(torch.ones(e, bs, 1), generator=gen)  # [E, B, 1] bootstrap
        loss = (weight * (out - t[idx][None]) ** 2).mean(dim=(1, 2)).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    w1 = w1.detach().view(d, e, h).permute(1, 0, 2).contiguous()  # [E, D, H]
    return (w1.numpy(), b1.detach().view(e, h).numpy().copy(), w2.detach().numpy().copy(),
            b2.detach().numpy().copy())


def _ridge(x: np.ndarray, z: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression weights [D, M] and intercept [M] of standardised targets."""
    xm = x.mean(0)
    xc = x - xm
    w = np.linalg.solve(xc.T @ xc + lam * np.eye(x.shape[1]), xc.T @ z)
    return w, -xm @ w


def _knn(train_fps: np.ndarray, y: np.ndarray, fps: np.ndarray, k: int = 5) -> np.ndarray:
    """Tanimoto-weighted mean of the k nearest training molecules' values: [N, M]."""
    sim = _tanimoto(fps, train_fps)
    top, idx = torch.from_numpy(sim).topk(k, dim=1)
    wts = (top + 1e-6) / (top + 1e-6).sum(1, keepdim=True)
    return (wts[..., None].numpy() * y[idx.numpy()]).sum(1)


def _tanimoto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[Na, Nb] float64 Tanimoto similarities of bit fingerprints (0/1)."""
    x, r = torch.from_numpy(a.astype(np.float32)), torch.from_numpy(b.astype(np.float32))
    common = x @ r.T
    return (common / (x.sum(1, keepdim=True) + r.sum(1)[None] - common).clamp_min(1)).double().numpy()


def _stand_in_assays(path: str, n_train: int, n_val: int, seed: int
                     ) -> tuple[list[str], list, np.ndarray, list[str]]:
    """A seeded sample of ``n_train + n_val`` molecules of a SMILES CSV: (SMILES, RDKit
    molecules, noisy stand-in assay values [N, 4], their names)."""
    import gzip

    from rdkit.Chem import Crippen, QED

    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        lines = [ln.split(",")[0].strip() for ln in f][1:]
    rng = np.random.default_rng(seed)
    smiles = [lines[i] for i in rng.choice(len(lines), n_train + n_val, replace=False)]
    with quiet_rdkit():
        mols = [to_mol(s) for s in smiles]
    # stand-in assays: logP, QED (x10) and a similarity (x10) with measurement noise
    from rdkit import Chem, DataStructs
    from rdkit.Chem import rdFingerprintGenerator

    pairs = rdFingerprintGenerator.GetAtomPairGenerator(fpSize=2048)
    ref = pairs.GetFingerprint(Chem.MolFromSmiles(CELECOXIB))
    y = np.array([[Crippen.MolLogP(m), 10 * QED.qed(m), 2 * score_mol("sa", m),
                   10 * DataStructs.TanimotoSimilarity(pairs.GetFingerprint(m), ref)]
                  for m in mols])
    y = y + rng.normal(0, 0.3, y.shape)
    names = ["logp_noisy", "qed10_noisy", "sa2_noisy", "sim10_noisy"]
    return smiles, mols, y, names


def _scores(y: np.ndarray, pred: np.ndarray, names: list[str]) -> dict:
    """Held-out R², MAE and Spearman ρ of each objective, keyed "r2_NAME" and so on."""
    from scipy.stats import spearmanr

    m = metrics(y, pred, names)
    return {**{f"r2_{n}": m["r2"][n] for n in names}, **{f"mae_{n}": m["mae"][n] for n in names},
            **{f"spearman_{n}": round(float(spearmanr(y[:, j], pred[:, j])[0]), 4)
               for j, n in enumerate(names)}}


def compare(path: str, n_train: int, n_val: int, seed: int = 0, mlp: bool = True
            ) -> list[dict]:
    """R², MAE and fit seconds of ridge, kNN and (``mlp``) an MLP ensemble on molecules
    (``path``: a SMILES CSV) with noisy RDKit properties as stand-in assay values."""
    smiles, mols, y, names = _stand_in_assays(path, n_train, n_val, seed)
    fps = fingerprints(mols)
    tr, va = slice(0, n_train), slice(n_train, None)
    mean, std = y[tr].mean(0), y[tr].std(0)
    rows = []

    def add(model: str, pred: np.ndarray, seconds: float) -> None:
        rows.append({"model": model, "n_train": n_train, "seconds": round(seconds, 1),
                     **_scores(y[va], pred, names)})

    for lam in (3.0, 10.0, 30.0):
        t0 = time.perf_counter()
        w, b = _ridge(fps[tr].astype(np.float64), (y[tr] - mean) / std, lam)
        add(f"ridge lambda={lam:g}", (fps[va] @ w + b) * std + mean, time.perf_counter() - t0)
    t0 = time.perf_counter()
    add("kNN-Tanimoto k=5", _knn(fps[tr], y[tr], fps[va]), time.perf_counter() - t0)
    t0 = time.perf_counter()
    proxy = fit_proxy(fps[tr], y[tr], names, fps[va], y[va], FitConfig(seed=seed))
    add("ridge bootstrap ensemble x5 lambda=10 (chosen)", proxy.predict_fps(fps[va])[0],
        time.perf_counter() - t0)
    t0 = time.perf_counter()
    gram = torch.from_numpy(_tanimoto(fps[tr], fps[tr]))
    gram.diagonal().add_(KernelConfig().ridge)
    alpha = torch.linalg.solve(gram, torch.from_numpy((y[tr] - mean) / std)).numpy()
    add(f"Tanimoto kernel ridge, bits, lambda={KernelConfig().ridge:g}",
        _tanimoto(fps[va], fps[tr]) @ alpha * std + mean, time.perf_counter() - t0)
    parsed = featurize(smiles)
    train_mols = parsed.take(np.arange(n_train))
    val_mols = parsed.take(np.arange(n_train, len(smiles)))
    default = KernelConfig()
    with_descriptors = default.descriptor_weight
    for lam, weight in ((default.ridge, 0.0), (0.3, 0.0), (default.ridge, with_descriptors),
                        (0.3, with_descriptors)):
        t0 = time.perf_counter()
        surrogate = fit_kernel(train_mols, y[tr], names, val_mols, y[va],
                               KernelConfig(ridge=lam, descriptor_weight=weight))
        add(f"MinMax kernel ridge, counts{' + descriptors' if weight else ''}, lambda={lam:g}"
            + (" (the screen's)" if (lam, weight) == (default.ridge, with_descriptors) else ""),
            surrogate.predict_molecules(val_mols), time.perf_counter() - t0)
    if mlp:
        t0 = time.perf_counter()
        w1, b1, w2, b2 = (torch.from_numpy(a) for a in
                          _fit_mlp_ensemble(fps[tr], (y[tr] - mean) / std, seed=seed))
        x = torch.from_numpy(fps[va].astype(np.float32))
        with torch.no_grad():
            z = torch.relu(x @ w1 + b1[:, None]) @ w2 + b2[:, None]  # [E, N, M]
        add("MLP ensemble 5x256, 40 epochs", z.mean(0).double().numpy() * std + mean,
            time.perf_counter() - t0)
    return rows


def _peak_rss_reset() -> int:
    """Reset this process's peak resident memory to its current one; return that, bytes."""
    Path("/proc/self/clear_refs").write_text("5")
    return _peak_rss()


def _peak_rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


class _Shared:
    """An array that a deep copy (scikit-learn's clone of a kernel's parameters) shares."""

    def __init__(self, a: np.ndarray):
        self.a = a

    def __deepcopy__(self, memo):
        return self


def _lookup_kernel(gram: np.ndarray, prior: np.ndarray):
    """A scikit-learn GP kernel that looks a precomputed kernel up: X [n, 1] holds row
    numbers into ``gram`` [rows, N] (the N training molecules first, whose rows they are
    too), ``prior`` [rows] is k(x, x); no hyperparameters, so nothing is optimised."""
    from sklearn.gaussian_process.kernels import Kernel

    class Lookup(Kernel):
        def __init__(self, gram=None, prior=None):
            self.gram, self.prior = gram, prior

        def __call__(self, X, Y=None, eval_gradient=False):
            i = X[:, 0].astype(np.int64)
            j = i if Y is None else Y[:, 0].astype(np.int64)
            return self.gram.a[np.ix_(i, j)]

        def diag(self, X):
            return self.prior.a[X[:, 0].astype(np.int64)]

        def is_stationary(self):
            return False

    return Lookup(_Shared(gram), _Shared(prior))


def compare_solvers(path: str, n_train: int, n_val: int, seed: int = 0) -> list[dict]:
    """The surrogate's kernel ridge (MinMax + descriptors, λ of KernelConfig) solved by molDT,
    scikit-learn and SciPy on the same float32 kernel matrix: held-out scores, solve and
    predict seconds (the MinMax kernels, computed once, excluded), peak resident memory
    above the inputs' (with the one copy of K + λI each fit factorises; run with
    MALLOC_MMAP_THRESHOLD_=65536, so that freed arrays leave it), and the largest difference
    of each from molDT's predictions (and spreads)."""
    from scipy.linalg import cho_factor, cho_solve
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.kernel_ridge import KernelRidge
    from threadpoolctl import threadpool_info

    blas = ", ".join(f"{i['internal_api']} {i.get('architecture') or ''}".strip()
                     for i in threadpool_info() if i["user_api"] == "blas")
    smiles, _, y, names = _stand_in_assays(path, n_train, n_val, seed)
    parsed = featurize(smiles)
    if not parsed.ok.all():
        raise SystemExit(f"{path}: {int((~parsed.ok).sum())} of the sample do not parse")
    train, val = parsed.take(np.arange(n_train)), parsed.take(np.arange(n_train, len(smiles)))
    y_va, cfg = y[n_train:], KernelConfig()
    mean, std = y[:n_train].mean(0), y[:n_train].std(0)
    z = torch.from_numpy((y[:n_train] - mean) / std).float()  # [N, M] as fit_kernel's
    t0 = time.perf_counter()
    linear, u = LinearPart.fit(train.skeletons, cfg.descriptor_weight)  # u [N, D]
    gram = minmax_kernel(train.counts, train.counts)  # [N, N] float32
    u_val = linear.features(val.skeletons)
    k_val = minmax_kernel(val.counts, train.counts)  # [V, N]
    shared = time.perf_counter() - t0
    whole = (gram + u @ u.T).numpy()  # K + U Uᵀ, for the solvers that take one matrix
    whole_val = (k_val + u_val @ u.T).numpy()  # [V, N]
    prior = (1 + u_val.square().sum(1)).double().numpy()  # k(x, x) of the held-out ones
    rows, ref = [], {}

    def add(solver: str, fit, predict, repeats: int = 2) -> None:
        fit_s = predict_s = np.inf  # the faster of ``repeats`` runs (the first warms up)
        for _ in range(repeats):
            base = _peak_rss_reset()
            t0 = time.perf_counter()
            model = fit()
            t1 = time.perf_counter()
            pred, sd = predict(model)  # [V, M] objectives' units; [V] spread on z or None
            t2 = time.perf_counter()
            peak = _peak_rss() - base
            fit_s, predict_s = min(fit_s, t1 - t0), min(predict_s, t2 - t1)
            del model
        if not ref:
            ref.update(pred=pred, sd=sd)
        d_pred = float(np.abs(pred - ref["pred"]).max())
        d_sd = (float(np.abs(sd - ref["sd"]).max()) if sd is not None and ref["sd"] is not None
                else None)
        rows.append({"solver": solver, "n_train": n_train, "n_val": n_val,
                     "fit_s": round(fit_s, 3), "predict_s": round(predict_s, 3),
                     "peak_mib": round(peak / 2 ** 20), "max_abs_diff_pred": d_pred,
                     "bit_identical_pred": bool(np.array_equal(pred, ref["pred"])),
                     "max_abs_diff_spread_z": d_sd, "kernels_s": round(shared, 1),
                     "numpy_blas": blas, "torch_blas": "mkl" if torch.backends.mkl.is_available() else "",
                     **_scores(y_va, pred, names)})
        tqdm.write(json.dumps(rows[-1]))  # after the timings and the peak; beside main's bar
        sys.stdout.flush()

    def moldt_fit() -> KernelSurrogate:
        alpha = solve_dual(gram.clone(), z, u, cfg.ridge)
        return KernelSurrogate(names, train.counts, alpha.numpy(), mean, std,
                               info={"fit": {"ridge": cfg.ridge}}, linear=linear, train_linear=u)

    def moldt_predict(s: KernelSurrogate, spread: bool = False):
        pred, sd = s.predict_kernel(k_val, u_val, val.ok, spread=spread)
        return pred, None if sd is None else sd[:, 0] / std[0]

    add("molDT solve_dual (torch, float32 Cholesky in place + Woodbury)", moldt_fit,
        moldt_predict)
    if n_train <= SPREAD_MOLECULES:  # then conditioned on every training molecule, as a GP's
        ref["sd"] = moldt_predict(moldt_fit(), spread=True)[1]
        add("molDT, mean + spread (its [N, N] kernel recomputed, float32 Cholesky)",
            moldt_fit, lambda m: moldt_predict(m, spread=True))
    check = moldt_fit().predict_molecules(val)  # the surrogate's own path, kernels and all
    if not np.array_equal(check, ref["pred"]):
        raise SystemExit("predict_kernel differs from predict_molecules")

    def unscaled(zp: np.ndarray) -> np.ndarray:
        return np.asarray(zp, dtype=np.float64) * std + mean

    for dtype in (np.float32, np.float64):
        add(f"sklearn KernelRidge(kernel='precomputed'), {np.dtype(dtype).name}",
            lambda d=dtype: KernelRidge(alpha=cfg.ridge, kernel="precomputed").fit(
                whole.astype(d, copy=False), z.numpy().astype(d)),
            lambda m, d=dtype: (unscaled(m.predict(whole_val.astype(d, copy=False))), None))

    def scipy_fit():
        a = whole.copy()  # cho_factor overwrites it, as molDT's factorisation does its own
        a.flat[::n_train + 1] += cfg.ridge
        # a.T: the symmetric matrix in the column-major order LAPACK overwrites (a would be copied)
        return cho_solve(cho_factor(a.T, lower=True, overwrite_a=True, check_finite=False),
                         z.numpy(), check_finite=False)

    add("scipy cho_factor/cho_solve, float32, in place", scipy_fit,
        lambda alpha: (unscaled(whole_val @ alpha), None))

    if n_train <= SPREAD_MOLECULES:  # molDT's spread is conditioned on them all, so comparable
        table = np.vstack([whole, whole_val]).astype(np.float64)  # [N + V, N]
        kern = _lookup_kernel(table, np.concatenate([np.diag(whole), prior]))
        add("sklearn GaussianProcessRegressor (lookup kernel), float64, mean + std",
            lambda: GaussianProcessRegressor(kern, alpha=cfg.ridge, optimizer=None).fit(
                np.arange(n_train, dtype=np.float64)[:, None], z.numpy().astype(np.float64)),
            lambda m: (lambda p: (unscaled(p[0]), np.asarray(p[1]).reshape(n_val, -1)[:, 0]))(
                m.predict(np.arange(n_train, n_train + n_val, dtype=np.float64)[:, None],
                          return_std=True)))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description="Compare proxy models on noisy RDKit "
                                     "properties of a SMILES CSV (README.md, section Learned proxies).")
    parser.add_argument("--input", required=True, help="SMILES CSV (first column), e.g. "
                        "MOSES's test split")
    parser.add_argument("--n_train", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--n_val", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no_mlp", action="store_true", help="Skip the (slow) MLP ensemble.")
    parser.add_argument("--solvers", action="store_true", help="Compare the surrogate's "
                        "solvers instead: molDT's, scikit-learn's and SciPy's (needs scikit-learn).")
    a = parser.parse_args()
    # one bar over the training sizes, advanced between them (each times its fits inside)
    bar = tqdm(a.n_train, desc="solvers" if a.solvers else "proxy models", unit="size",
               **bar_options())
    if a.solvers:
        for n in bar:
            compare_solvers(a.input, n, a.n_val, a.seed)  # prints its rows as they come
        return 0
    for n in bar:
        for row in compare(a.input, n, a.n_val, a.seed, mlp=not a.no_mlp):
            bar.write(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
