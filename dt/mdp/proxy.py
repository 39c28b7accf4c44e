"""Learned proxies for measured objectives (``build_dataset.py --proxy``).

A measured objective (an assay column) is known only for whole, measured molecules. A proxy
is a regressor fitted on the training split's measured molecules that predicts the value of
any molecule, partial ones included, so that intermediate states get dense rewards and
generation can decrement the return-to-go by the predicted change (see ``dt.data.builder``
and ``dt.generate.rollout``).

* Input: Morgan bit fingerprints, radius 2, 2048 bits (RDKit's ``rdFingerprintGenerator``).
* Model: an ensemble of E ridge regressions (one output per measured objective, targets
  standardised), each member fitted in closed form on its own seeded bootstrap resample.
  The prediction is the members' mean, the *spread* their standard deviation.
  ``bench/proxy_models.py`` compares it with an MLP ensemble and Tanimoto kNN on noisy RDKit
  properties:
  ridge had the best held-out R² and MAE at a small fraction of the MLP's fit time
  (docs/proxy.md, "Why ridge").
* Domain: a molecule whose largest Tanimoto similarity to the proxy's training molecules is
  under :data:`DOMAIN_THRESHOLD` (0.3) is outside the proxy's domain (flagged in outputs).

On disk (a dataset's or a model's ``proxy/`` directory): ``proxy.safetensors`` (the weights
[E, D, M] and intercepts [E, M], float32 and the training fingerprints packed 8 bits per byte, uint8) and
``proxy.json`` (format, objectives, normalisation, fit settings, validation R² and MAE, and a
digest of the weights file). Loading reads safetensors and JSON only: nothing is unpickled,
no code runs.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from rdkit import Chem
from rdkit.Chem import rdFingerprintGenerator
from tqdm.auto import tqdm

from dt.chem.molecules import quiet_rdkit, to_mol
from dt.utils.files import file_digest, read_config_and_tensors, write_atomic, write_text_atomic

PROXY_DIR = "proxy"  # inside a dataset or model directory
WEIGHTS = "proxy.safetensors"
CONFIG = "proxy.json"
PROXY_FORMAT = "moldt-proxy"
PROXY_VERSION = 1
FP_RADIUS = 2
FP_BITS = 2048
DOMAIN_THRESHOLD = 0.3  # max Tanimoto to the training molecules below this: out of domain
MIN_TRAIN = 20  # fewer training molecules than this: no proxy can be fitted meaningfully
MIN_VALIDATION = 5  # fewer validation molecules: a seeded part of the training split instead

_FPGEN = rdFingerprintGenerator.GetMorganGenerator(radius=FP_RADIUS, fpSize=FP_BITS)
_TENSORS = ("weight", "bias", "train_bits")


class ProxyError(ValueError):
    """A one-line, user-facing error about a proxy: too little data to fit, a missing or
    corrupt proxy file."""


# -- fingerprints ----------------------------------------------------------------------------


def fingerprints(mols: Sequence[Chem.Mol | None]) -> np.ndarray:
    """[N, FP_BITS] uint8 (0/1) Morgan bit fingerprints; a None molecule gets a zero row."""
    out = np.zeros((len(mols), FP_BITS), dtype=np.uint8)
    for i, mol in enumerate(mols):
        if mol is not None:
            out[i] = _FPGEN.GetFingerprintAsNumPy(mol)
    return out


def smiles_fingerprints(smiles: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Fingerprints [N, FP_BITS] of SMILES and which parsed ([N] bool; a blank or
    unparseable one gets a zero row and False). One molecule at a time: a list of N RDKit
    molecules would hold hundreds of MB for a training split."""
    out = np.zeros((len(smiles), FP_BITS), dtype=np.uint8)
    ok = np.zeros(len(smiles), dtype=bool)
    with quiet_rdkit():
        for i, smi in enumerate(smiles):
            mol = to_mol(smi) if smi else None
            if mol is not None:
                out[i], ok[i] = _FPGEN.GetFingerprintAsNumPy(mol), True
    return out, ok


def max_tanimoto(fps: np.ndarray, reference_bits: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """[N] largest Tanimoto similarity of each fingerprint ``fps`` [N, FP_BITS] (0/1) to the
    reference fingerprints ``reference_bits`` [R, FP_BITS / 8] (packed, ``np.packbits``);
    0 for an empty fingerprint or no reference. The reference is unpacked ``chunk`` rows at a
    time, so memory stays at [chunk, FP_BITS] floats whatever R is."""
    if len(fps) > chunk:  # queries a chunk at a time too: memory [chunk, chunk], not [N, C]
        return np.concatenate([max_tanimoto(fps[lo:lo + chunk], reference_bits, chunk)
                               for lo in range(0, len(fps), chunk)])
    x = torch.from_numpy(fps.astype(np.float32))  # [N, D]
    n_x = x.sum(1, keepdim=True)  # [N, 1] bits on
    best = torch.zeros(len(fps))
    for lo in range(0, len(reference_bits), chunk):
        ref = torch.from_numpy(np.unpackbits(reference_bits[lo:lo + chunk], axis=1)
                               [:, :FP_BITS].astype(np.float32))  # [C, D]
        common = x @ ref.T  # [N, C] bits on in both
        union = n_x + ref.sum(1)[None, :] - common
        sim = torch.where(union > 0, common / union.clamp_min(1), torch.zeros(()))
        best = torch.maximum(best, sim.max(1).values)
    return best.numpy().astype(np.float64)


# -- the ensemble ----------------------------------------------------------------------------


@dataclass
class FitConfig:
    """How the ridge ensemble is fitted (recorded in proxy.json)."""

    members: int = 5
    ridge: float = 10.0  # L2 penalty on standardised targets (docs/proxy.md, "Why ridge")
    seed: int = 0


class Proxy:
    """A bootstrap ensemble of E ridge regressions over Morgan fingerprints predicting M
    measured objectives.

    ``weight`` [E, D, M] and ``bias`` [E, M] (float32) map a fingerprint to standardised
    targets; ``mean`` / ``std`` [M] undo the standardisation. ``train_bits`` [N, D / 8]
    (uint8, packed) are the training molecules' fingerprints, for the domain check. ``info``
    holds what proxy.json records besides (fit settings, validation metrics).
    """

    def __init__(self, names: list[str], weight: np.ndarray, bias: np.ndarray,
                 mean: np.ndarray, std: np.ndarray, train_bits: np.ndarray,
                 info: dict | None = None):
        self.names = list(names)
        self.weight = torch.from_numpy(np.ascontiguousarray(weight, np.float32))
        self.bias = torch.from_numpy(np.ascontiguousarray(bias, np.float32))
        self.mean = np.asarray(mean, dtype=np.float64)
        self.std = np.asarray(std, dtype=np.float64)
        self.train_bits = np.ascontiguousarray(train_bits, dtype=np.uint8)
        self.info = dict(info or {})

    @property
    def validation(self) -> dict:
        """{"r2": {name: R²}, "mae": {name: MAE}, "molecules": n, "source": ...}."""
        return self.info.get("validation", {})

    # -- prediction --------------------------------------------------------------------------

    @torch.no_grad()
    def predict_fps(self, fps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prediction and ensemble spread, both [N, M] float64 in the objectives' units, of
        fingerprints ``fps`` [N, FP_BITS] (0/1)."""
        if len(fps) == 0:
            return np.zeros((0, len(self.names))), np.zeros((0, len(self.names)))
        x = torch.from_numpy(fps.astype(np.float32))  # [N, D]
        z = torch.matmul(x, self.weight) + self.bias[:, None, :]  # [E, N, M]
        y = z.double().numpy() * self.std + self.mean
        return y.mean(0), y.std(0)

    def predict_mols(self, mols: Sequence[Chem.Mol | None]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_fps` of molecules; NaN rows for a None molecule."""
        mean, spread = self.predict_fps(fingerprints(mols))
        bad = np.array([m is None for m in mols], dtype=bool)
        mean[bad], spread[bad] = np.nan, np.nan
        return mean, spread

    def predict(self, smiles: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_fps` of SMILES; NaN rows for a blank or unparseable one."""
        fps, ok = smiles_fingerprints(smiles)
        mean, spread = self.predict_fps(fps)
        mean[~ok], spread[~ok] = np.nan, np.nan
        return mean, spread

    def similarity(self, smiles: Sequence[str]) -> np.ndarray:
        """[N] largest Tanimoto similarity to the proxy's training molecules (NaN for a blank
        or unparseable SMILES)."""
        fps, ok = smiles_fingerprints(smiles)
        sim = max_tanimoto(fps, self.train_bits)
        sim[~ok] = np.nan
        return sim

    def in_domain(self, smiles: Sequence[str], threshold: float = DOMAIN_THRESHOLD
                  ) -> np.ndarray:
        """[N] bool: the largest Tanimoto to a training molecule is at least ``threshold``
        (False for an unparseable SMILES)."""
        return np.nan_to_num(self.similarity(smiles), nan=-1.0) >= threshold

    # -- files -------------------------------------------------------------------------------

    def payload(self, with_training: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON config, tensors) as written to disk; ``with_training=False`` leaves out the
        training fingerprints (a builder's workers only predict)."""
        tensors = {"weight": self.weight.numpy(), "bias": self.bias.numpy(),
                   "train_bits": self.train_bits if with_training
                   else np.zeros((0, FP_BITS // 8), dtype=np.uint8)}
        config = {"format": PROXY_FORMAT, "version": PROXY_VERSION, "objectives": self.names,
                  "fingerprint": {"type": "morgan_bits", "radius": FP_RADIUS, "bits": FP_BITS},
                  "model": "ridge_bootstrap_ensemble", "normalization": {"mean": self.mean.tolist(),
                                                             "std": self.std.tolist()},
                  "domain": {"metric": "max Tanimoto to a training molecule",
                             "threshold": DOMAIN_THRESHOLD,
                             "training_molecules": int(len(self.train_bits))},
                  **{k: v for k, v in self.info.items()
                     if k not in ("format", "version", "objectives", "fingerprint", "model",
                                  "normalization", "domain", "weights_blake2b")}}
        return config, tensors

    @classmethod
    def from_payload(cls, config: dict, tensors: dict[str, np.ndarray], where: str = "proxy"
                     ) -> Proxy:
        """The proxy of a (JSON config, tensors) pair; ProxyError (one line) when they are not
        a molDT proxy of this version or their shapes disagree."""
        if not isinstance(config, dict) or config.get("format") != PROXY_FORMAT:
            raise ProxyError(f"{where}: not a molDT proxy (format "
                             f"{config.get('format') if isinstance(config, dict) else None!r})")
        if config.get("version") != PROXY_VERSION:
            raise ProxyError(f"{where}: proxy version {config.get('version')!r}, this molDT "
                             f"reads version {PROXY_VERSION}")
        missing = [k for k in _TENSORS if k not in tensors]
        if missing or set(tensors) - set(_TENSORS):
            raise ProxyError(f"{where}: proxy tensors {sorted(tensors)}, expected "
                             f"{list(_TENSORS)}")
        try:
            names = [str(n) for n in config["objectives"]]
            mean = np.asarray(config["normalization"]["mean"], dtype=np.float64)
            std = np.asarray(config["normalization"]["std"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise ProxyError(f"{where}: proxy.json lacks or garbles {err}") from None
        weight, bias, bits = (tensors[k] for k in _TENSORS)
        m = len(names)
        e = weight.shape[0] if weight.ndim == 3 else 0
        shapes_ok = (e > 0 and weight.shape == (e, FP_BITS, m) and bias.shape == (e, m)
                     and mean.shape == (m,) and std.shape == (m,) and bits.ndim == 2
                     and bits.shape[1] == FP_BITS // 8 and bits.dtype == np.uint8)
        if not shapes_ok:
            raise ProxyError(f"{where}: proxy shapes do not fit together (weight "
                             f"{weight.shape}, bias {bias.shape}, {m} objectives, train_bits "
                             f"{bits.shape})")
        if not all(np.isfinite(a).all() for a in (weight, bias, mean, std)) or (std <= 0).any():
            raise ProxyError(f"{where}: proxy holds NaN or infinite values")
        info = {k: v for k, v in config.items() if k not in ("normalization",)}
        return cls(names, weight, bias, mean, std, bits, info)

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/proxy.safetensors`` and ``directory/proxy.json``, each atomically
        (the JSON last: it holds the weights' digest, so a torn pair fails to load)."""
        from safetensors.numpy import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        config, tensors = self.payload()
        write_atomic(d / WEIGHTS, lambda tmp: save_file(tensors, tmp))
        config["weights_blake2b"] = file_digest(d / WEIGHTS)
        write_text_atomic(d / CONFIG, json.dumps(config, indent=1))
        return d

    @classmethod
    def load(cls, directory: str | Path) -> Proxy:
        """Read a proxy directory: safetensors and JSON only, nothing unpickled. ProxyError
        (one line) when a file is missing, unreadable, altered (its digest) or inconsistent."""
        d = Path(directory)
        config, tensors = read_config_and_tensors(d, CONFIG, WEIGHTS, ProxyError, "proxy")
        return cls.from_payload(config, tensors, str(d))


def load_proxy(directory: str | Path) -> Proxy | None:
    """The proxy in ``directory/proxy`` (a dataset or model directory), or None if it has
    none. Raises ProxyError for a corrupt one."""
    d = Path(directory) / PROXY_DIR
    return Proxy.load(d) if d.exists() else None


# -- fitting ---------------------------------------------------------------------------------


def metrics(y: np.ndarray, pred: np.ndarray, names: list[str]) -> dict:
    """{"r2": {name: R²}, "mae": {name: MAE}} of predictions ``pred`` against ``y`` [N, M]
    (R² = 1 - SSE / SST; NaN when y is constant)."""
    out: dict = {"r2": {}, "mae": {}}
    for j, n in enumerate(names):
        sst = float(((y[:, j] - y[:, j].mean()) ** 2).sum())
        sse = float(((y[:, j] - pred[:, j]) ** 2).sum())
        out["r2"][n] = round(1 - sse / sst, 4) if sst > 0 else float("nan")
        out["mae"][n] = round(float(np.abs(y[:, j] - pred[:, j]).mean()), 4)
    return out


def fit_proxy(fps: np.ndarray, y: np.ndarray, names: list[str], val_fps: np.ndarray,
              val_y: np.ndarray, cfg: FitConfig | None = None, progress: bool = False,
              validation_source: str = "validation split") -> Proxy:
    """Fit the ridge ensemble on fingerprints ``fps`` [N, FP_BITS] (0/1) with values ``y``
    [N, M] and score it on ``val_fps`` / ``val_y`` (R², MAE per objective, in ``info``).

    The same data and seed give the same proxy (on one machine). Raises ProxyError for fewer
    than MIN_TRAIN training or MIN_VALIDATION validation molecules, or non-finite values.
    """
    cfg = cfg or FitConfig()
    y = np.asarray(y, dtype=np.float64).reshape(len(fps), len(names))
    val_y = np.asarray(val_y, dtype=np.float64).reshape(len(val_fps), len(names))
    if len(fps) < MIN_TRAIN:
        raise ProxyError(f"--proxy needs at least {MIN_TRAIN} training molecules with a "
                         f"measured value, got {len(fps)}")
    if len(val_fps) < MIN_VALIDATION:
        raise ProxyError(f"--proxy needs at least {MIN_VALIDATION} validation molecules to "
                         f"score the proxy, got {len(val_fps)}")
    if not (np.isfinite(y).all() and np.isfinite(val_y).all()):
        raise ProxyError("--proxy: a measured value is not finite")
    t0 = time.perf_counter()
    mean, std = y.mean(0), y.std(0)
    std = np.where(std > 1e-12, std, 1.0)  # a constant column: predict its mean
    weight, bias = _fit_ridge_ensemble(fps, (y - mean) / std, cfg, progress)
    proxy = Proxy(names, weight, bias, mean, std, np.packbits(fps.astype(bool), axis=1))
    pred, _ = proxy.predict_fps(val_fps)
    proxy.info = {"fit": asdict(cfg), "fit_seconds": round(time.perf_counter() - t0, 2),
                  "training_molecules": int(len(fps)),
                  "validation": {**metrics(val_y, pred, names), "molecules": int(len(val_fps)),
                                 "source": validation_source}}
    return proxy


def _fit_ridge_ensemble(fps: np.ndarray, z: np.ndarray, cfg: FitConfig, progress: bool,
                        chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """E ridge regressions, each on its own bootstrap resample (seeded counts c [N]): with
    A = sqrt(C) Xc and b = sqrt(C) zc (X and z centred by the resample's means), w solves
    (AᵀA + λI) w = Aᵀb; for fewer resampled rows R than bits D the same w is Aᵀ(AAᵀ + λI)⁻¹b,
    an [R, R] system instead of [D, D]. ``z`` [N, M] are standardised targets. Returns
    weight [E, D, M] and bias [E, M] (float32)."""
    n, m = z.shape
    rng = np.random.default_rng(cfg.seed)
    weights, biases = [], []
    for _ in tqdm(range(cfg.members), desc="fitting proxy", unit="member",
                  disable=not progress, file=sys.stderr):
        c = np.bincount(rng.integers(0, n, n), minlength=n).astype(np.float64)  # [N]
        rows = np.flatnonzero(c)
        sw = np.sqrt(c[rows])[:, None]  # [R, 1]
        # the resample's means; fps stays uint8 (a float64 copy would be 8x its size)
        xm = sum(c[lo:lo + chunk] @ fps[lo:lo + chunk].astype(np.float32)
                 for lo in range(0, n, chunk)) / c.sum()  # [D]
        zm = (c @ z) / c.sum()  # [M]

        def a_rows(lo: int, hi: int) -> np.ndarray:  # rows lo:hi of A, [<=chunk, D]
            return (fps[rows[lo:hi]] - xm) * sw[lo:hi]
        b = (z[rows] - zm) * sw  # [R, M]
        if len(rows) < FP_BITS:
            a = a_rows(0, len(rows))
            w = a.T @ np.linalg.solve(a @ a.T + cfg.ridge * np.eye(len(rows)), b)
        else:  # AᵀA accumulated a chunk of rows at a time: memory [chunk, D], not [R, D]
            gram, rhs = cfg.ridge * np.eye(FP_BITS), np.zeros((FP_BITS, m))
            for lo in range(0, len(rows), chunk):
                a = a_rows(lo, lo + chunk)
                gram += a.T @ a
                rhs += a.T @ b[lo:lo + chunk]
            w = np.linalg.solve(gram, rhs)
        weights.append(w)
        biases.append(zm - xm @ w)
    return np.stack(weights).astype(np.float32), np.stack(biases).astype(np.float32)
