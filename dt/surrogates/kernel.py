"""Kernel ridge regression over Morgan count fingerprints and descriptors (the surrogate
screen's model; its accuracy, cost and the solvers compared for it: docs/surrogate.md).

The screen (``dt.surrogates.surrogate``) ranks a policy's candidates by predicted objective
values, so it needs the most accurate regressor the logs allow. The MinMax kernel (the
Tanimoto kernel generalised to counts, k(a, b) = Σ min(a_i, b_i) / Σ max(a_i, b_i)) is the
standard QSAR kernel on count fingerprints, but it reads a fragment no training molecule has
as nothing, so it predicts a policy's unusual candidates as ordinary ones. So the kernel is
MinMax plus a linear kernel on eight standardised descriptors of fragment commonness and
skeletal complexity (``dt.surrogates.descriptors``): k = k_MinMax + s / D φ(a)·φ(b), s =
``KernelConfig.descriptor_weight`` (0 gives the MinMax kernel alone).

* Input: Morgan count fingerprints, radius 2, 2048 bits, each count capped at
  :data:`COUNT_CAP`, and their MinMax kernel (``dt.surrogates.minmax``).
* Model: α solves (K + U Uᵀ + λI) α = z, K [N, N] the training molecules' MinMax kernel, U
  [N, D] their scaled descriptors (:class:`LinearPart`), z their standardised values; a
  prediction is k(x, training) α + u(x) Uᵀα, in the objectives' units. One float32 Cholesky
  factorisation of K + λI, in place (:func:`solve_dual`): [N, N] once in memory, so at most
  :data:`MAX_MOLECULES` training molecules (a seeded sample of more); the rank-D linear part
  enters by the Woodbury identity, a [D, D] solve.
* Spread: the prediction is the posterior mean of a Gaussian process on the standardised
  values (prior covariance k, noise λ); its posterior sd, sqrt(k(x, x) − k_Sᵀ (K_SS + λI)⁻¹
  k_S) training sd (k the whole kernel), is near 0 for a training molecule's close analogue
  and near one training sd for a molecule like none of them. It is conditioned on a seeded
  sample S of at most :data:`SPREAD_MOLECULES` training molecules (a Cholesky factor of
  [S, S], built when first asked for): fewer molecules can only widen it, so it is an upper
  bound of the whole set's.

On disk: ``surrogate.safetensors`` (the training molecules' sparse counts, α [N, M] float32;
with descriptors also the fragment table and U [N, D]) and ``surrogate.json`` (format,
objectives, normalisation, the descriptors' names, mean, std and weight, fit settings,
validation R² and MAE, a digest of the weights file). Loading reads safetensors and JSON
only; a file of another format version is a one-line :class:`OutdatedSurrogate` error.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dt.mdp.proxy import ProxyError, metrics
from dt.surrogates.descriptors import DESCRIPTORS, ENV_RADIUS, FragmentTable, Skeletons, describe
# the count fingerprints and their MinMax kernel, re-exported: callers import them from here
from dt.surrogates.minmax import (COUNT_CAP, FP_BITS, FP_RADIUS, KERNEL_PAIRS_PER_UNIT,  # noqa: F401
                                  TOKENS, Counts, Molecules, featurize, minmax_kernel)
from dt.utils.files import file_digest, read_config_and_tensors, write_atomic, write_text_atomic

WEIGHTS = "surrogate.safetensors"
CONFIG = "surrogate.json"
FORMAT = "moldt-kernel-surrogate"
VERSION = 2  # the format written and the only one read (1, without the descriptors, is not)
MAX_MOLECULES = 20_000  # the kernel matrix [N, N] float32: 1.6 GB at this size
SPREAD_MOLECULES = 2_000  # the spread's Gaussian process is conditioned on this many at most
# The fit's progress bar (dt.surrogates.surrogate.fit_surrogate) counts work in units of one
# molecule's fingerprint (KERNEL_PAIRS_PER_UNIT kernel entries). On the 2-core machine under
# load the Cholesky factorisation ran at about 10 GFLOP/s: its time left is an estimate from
# these ratios, and the factorisation (one LAPACK call, 2/3 of the work at 18,000 molecules)
# moves the bar once, when it ends.
CHOLESKY_FLOPS_PER_UNIT = 1.5e7
MIN_TRAIN = 20
MIN_VALIDATION = 5
_TENSORS = ("indptr", "bits", "counts", "alpha")
_LINEAR_TENSORS = ("fragment_ids", "fragment_molecules", "linear")


class KernelError(ProxyError):
    """A one-line, user-facing error: too little data to fit, a missing or corrupt file (a
    ProxyError, so that a caller handles both learned regressors alike)."""


class OutdatedSurrogate(KernelError):
    """A surrogate file of an older format version (``version``), which this molDT does not
    read: the caller names the command that rebuilds it."""

    def __init__(self, message: str, version: object):
        super().__init__(message)
        self.version = version


@dataclass
class KernelConfig:
    """How the kernel ridge is fitted (recorded in surrogate.json)."""

    ridge: float = 0.03  # λ on standardised targets: on a plateau from 0.01 to 0.1
    seed: int = 0  # the sample of MAX_MOLECULES when there are more
    # s, the linear part's weight: k = MinMax + s / D φ·φ over the D standardised descriptors
    # (dt.surrogates.descriptors); 0: the MinMax kernel alone. At 1 the linear part has the MinMax
    # part's prior variance; its D weights then shrink by a penalty λ D / s, which thousands
    # of molecules outweigh, so a larger s changes little
    descriptor_weight: float = 1.0


def fit_work(n_train: int, n_val: int) -> float:
    """The work of :func:`fit_kernel` on ``n_train`` molecules scored on ``n_val``, in the
    progress bar's units (one molecule's fingerprint): the [n, n] kernel, its Cholesky
    factorisation (n³/3 operations) and the validation kernel, n = min(n_train, MAX_MOLECULES)."""
    n = min(n_train, MAX_MOLECULES)
    return (n * n + n_val * n) / KERNEL_PAIRS_PER_UNIT + n ** 3 / 3 / CHOLESKY_FLOPS_PER_UNIT


def _stage(bar: tqdm | None, stage: str) -> None:
    """Name the fit's stage in the bar's postfix, redrawn within the bar's own interval."""
    if bar is not None:
        bar.set_postfix_str(stage, refresh=False)
        bar.update(0)


# -- the model -------------------------------------------------------------------------------


@dataclass
class LinearPart:
    """The kernel's linear part, k_lin(a, b) = u(a)·u(b) with u = sqrt(s / D) (φ − mean) / std,
    φ the D raw descriptors (``dt.surrogates.descriptors``) and s the weight: the fragment table they
    are counted against, and the training molecules' mean and std [D] of each."""

    table: FragmentTable
    mean: np.ndarray  # [D] float64
    std: np.ndarray  # [D] float64, > 0
    weight: float  # s > 0

    @classmethod
    def fit(cls, train: Skeletons, weight: float) -> tuple[LinearPart, torch.Tensor]:
        """The part of the parsed molecules ``train`` (each left out of its own fragment
        frequencies) and their features u [N, D] float32."""
        table = FragmentTable.count(train)
        raw = describe(train, table, leave_out=True)  # [N, D]
        std = raw.std(0)
        part = cls(table, raw.mean(0), np.where(std > 1e-12, std, 1.0), float(weight))
        return part, part._scaled(raw)

    def features(self, sk: Skeletons) -> torch.Tensor:
        """[N, D] float32 u of new molecules (0 rows for one that did not parse)."""
        return self._scaled(describe(sk, self.table))

    def _scaled(self, raw: np.ndarray) -> torch.Tensor:
        u = (raw - self.mean) / self.std * np.sqrt(self.weight / len(self.mean))
        return torch.from_numpy(np.nan_to_num(u, nan=0.0)).float()


class KernelSurrogate:
    """Kernel ridge over N training molecules, predicting M objectives: the MinMax kernel of
    their count fingerprints plus, where ``linear`` is given, the linear kernel of their
    descriptors.

    ``train`` the training molecules' counts, ``alpha`` [N, M] float32 the dual weights on
    standardised targets, ``mean`` / ``std`` [M] undo the standardisation; ``linear`` the
    descriptors' part and ``train_linear`` [N, D] the training molecules' u (both None for the
    MinMax kernel alone); ``info`` holds what surrogate.json records besides (fit settings,
    validation metrics).
    """

    def __init__(self, names: list[str], train: Counts, alpha: np.ndarray, mean: np.ndarray,
                 std: np.ndarray, info: dict | None = None, linear: LinearPart | None = None,
                 train_linear: torch.Tensor | None = None):
        self.names = list(names)
        self.train = train
        self.alpha = torch.from_numpy(np.ascontiguousarray(alpha, np.float32))
        self.mean = np.asarray(mean, dtype=np.float64)
        self.std = np.asarray(std, dtype=np.float64)
        self.info = dict(info or {})
        self.linear = linear
        self.train_linear = train_linear  # [N, D] float32
        # the linear part's primal weights, Σ_n u_n α_n [D, M]: a prediction is k α + u(x) w
        self._linear_weights = (None if linear is None else train_linear.T @ self.alpha)
        self._spread_basis: tuple[np.ndarray, torch.Tensor] | None = None  # (rows, factor)

    @property
    def validation(self) -> dict:
        """{"r2": {name: R²}, "mae": {name: MAE}, "molecules": n, "source": ...}."""
        return self.info.get("validation", {})

    def predict_molecules(self, mols: Molecules) -> np.ndarray:
        """[N, M] float64 predictions in the objectives' units; NaN rows where ``ok`` is False."""
        return self._predict(mols, spread=False)[0]

    def predict(self, smiles: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(predictions [N, M], spreads [N, M]) of SMILES in the objectives' units, the
        interface of ``dt.mdp.proxy.Proxy.predict``: the spread is the Gaussian process's posterior
        standard deviation (module docstring). NaN rows for a blank or unparseable SMILES."""
        return self._predict(featurize(smiles), spread=True)

    def _predict(self, mols: Molecules, spread: bool) -> tuple[np.ndarray, np.ndarray | None]:
        u = None if self.linear is None else self.linear.features(mols.skeletons)  # [N, D]
        return self.predict_kernel(minmax_kernel(mols.counts, self.train), u, mols.ok, spread)

    @torch.no_grad()
    def predict_kernel(self, k: torch.Tensor, u: torch.Tensor | None, ok: np.ndarray,
                       spread: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`predict` from N molecules' MinMax kernel ``k`` [N, Ntrain] against the
        training molecules, their linear part's features ``u`` [N, D] (None without one) and
        ``ok`` [N]; (predictions, spreads or None)."""
        z = k @ self.alpha  # [N, M]
        if u is not None:
            z += u @ self._linear_weights
        y = z.double().numpy() * self.std + self.mean
        bad = ~ok
        y[bad] = np.nan
        if not spread:
            return y, None
        rows, factor = self._spread_factor()
        # v = k(x, x) - k_S^T (K_SS + λI)^-1 k_S, with k(x, x) = 1 + |u(x)|² for a molecule
        # with bits: h = L^-1 k_S [S, N], v = k(x, x) - Σ h²; rounding may take it below 0
        k_s = k[:, rows].T.contiguous()  # [S, N]
        prior = torch.ones(len(k))
        if u is not None:
            k_s += self.train_linear[rows] @ u.T
            prior += u.square().sum(1)
        h = torch.linalg.solve_triangular(factor, k_s, upper=False)
        var = (prior - h.square().sum(0)).clamp_min_(0.0).double().numpy()  # [N]
        sd = np.sqrt(var)[:, None] * self.std  # [N, M]: one kernel, so one v for every objective
        sd[bad] = np.nan
        return y, sd

    def _spread_factor(self) -> tuple[np.ndarray, torch.Tensor]:
        """(rows S of the training molecules, the Cholesky factor of K_SS + λI), built once."""
        if self._spread_basis is None:
            n = len(self.train)
            rows = (np.arange(n) if n <= SPREAD_MOLECULES else
                    np.sort(np.random.default_rng(0).choice(n, SPREAD_MOLECULES, replace=False)))
            sub = self.train.take(rows)
            gram = minmax_kernel(sub, sub)  # [S, S]
            if self.linear is not None:
                gram += self.train_linear[rows] @ self.train_linear[rows].T
            gram.diagonal().add_(float(self.info.get("fit", {}).get("ridge", KernelConfig.ridge)))
            factor, info = torch.linalg.cholesky_ex(gram)
            if int(info) != 0:
                raise KernelError("the surrogate's kernel matrix is not positive definite")
            self._spread_basis = (rows, factor)
        return self._spread_basis

    # -- files -------------------------------------------------------------------------------

    def save(self, directory: str | Path) -> Path:
        """Write ``directory/surrogate.safetensors`` and ``surrogate.json``, each atomically
        (the JSON last: it holds the weights' digest, so a torn pair fails to load)."""
        from safetensors.numpy import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        tensors = {"indptr": self.train.indptr, "bits": self.train.bits,
                   "counts": self.train.counts, "alpha": self.alpha.numpy()}
        descriptors = None
        if self.linear is not None:
            tensors |= {"fragment_ids": self.linear.table.ids,
                        "fragment_molecules": self.linear.table.molecules,
                        "linear": self.train_linear.numpy()}
            descriptors = {"names": list(DESCRIPTORS), "mean": self.linear.mean.tolist(),
                           "std": self.linear.std.tolist(), "weight": self.linear.weight,
                           "environment_radius": ENV_RADIUS}
        write_atomic(d / WEIGHTS, lambda tmp: save_file(tensors, tmp))
        config = {"format": FORMAT, "version": VERSION, "objectives": self.names,
                  "fingerprint": {"type": "morgan_counts", "radius": FP_RADIUS, "bits": FP_BITS,
                                  "count_cap": COUNT_CAP},
                  "model": ("minmax_kernel_ridge" if self.linear is None else
                            "minmax_plus_linear_descriptor_kernel_ridge"),
                  "normalization": {"mean": self.mean.tolist(), "std": self.std.tolist()},
                  "descriptors": descriptors,
                  **{k: v for k, v in self.info.items()
                     if k not in ("format", "version", "objectives", "fingerprint", "model",
                                  "normalization", "descriptors", "weights_blake2b")},
                  "weights_blake2b": file_digest(d / WEIGHTS)}
        write_text_atomic(d / CONFIG, json.dumps(config, indent=1))
        return d

    @classmethod
    def load(cls, directory: str | Path) -> KernelSurrogate:
        """Read a surrogate directory: safetensors and JSON only, nothing unpickled.
        KernelError (one line) when a file is missing, unreadable, altered or inconsistent."""
        d = Path(directory)
        config, t = read_config_and_tensors(d, CONFIG, WEIGHTS, KernelError, "surrogate")
        if config.get("format") != FORMAT:
            raise KernelError(f"{d}: not a molDT kernel surrogate")
        version = config.get("version")
        if isinstance(version, int) and 1 <= version < VERSION:
            raise OutdatedSurrogate(f"{d} was written by an older molDT (format {version})",
                                    version)
        if version != VERSION:
            raise KernelError(f"{d}: surrogate version {version!r}, this molDT reads version "
                              f"{VERSION}")
        if not isinstance(config.get("weights_blake2b"), str):
            raise KernelError(f"{d / CONFIG} records no digest of {WEIGHTS}")
        try:
            names = [str(n) for n in config["objectives"]]
            mean = np.asarray(config["normalization"]["mean"], dtype=np.float64)
            std = np.asarray(config["normalization"]["std"], dtype=np.float64)
            desc = config.get("descriptors")  # None: the MinMax kernel alone (weight 0)
            if desc is not None:
                if list(desc["names"]) != list(DESCRIPTORS):
                    raise ValueError(f"descriptors {desc['names']}")
                desc_mean = np.asarray(desc["mean"], dtype=np.float64)
                desc_std = np.asarray(desc["std"], dtype=np.float64)
                weight = float(desc["weight"])
        except (KeyError, TypeError, ValueError) as err:
            raise KernelError(f"{d}: surrogate.json lacks or garbles {err}") from None
        expected = _TENSORS + (_LINEAR_TENSORS if desc is not None else ())
        if sorted(t) != sorted(expected):
            raise KernelError(f"{d}: surrogate tensors {sorted(t)}, expected {list(expected)}")
        indptr, alpha = t["indptr"], t["alpha"]
        n, m = len(indptr) - 1, len(names)
        ok = (n >= 1 and alpha.shape == (n, m) and mean.shape == (m,) and std.shape == (m,)
              and indptr[0] == 0 and indptr[-1] == len(t["bits"]) == len(t["counts"])
              and (np.diff(indptr) >= 0).all() and np.isfinite(alpha).all()
              and (std > 0).all() and ((t["bits"] >= 0) & (t["bits"] < FP_BITS)).all()
              and ((t["counts"] >= 1) & (t["counts"] <= COUNT_CAP)).all())
        linear = train_linear = None
        if ok and desc is not None:
            dims = len(DESCRIPTORS)
            ids, with_id = t["fragment_ids"], t["fragment_molecules"]
            ok = (desc_mean.shape == desc_std.shape == (dims,) and (desc_std > 0).all()
                  and weight > 0 and t["linear"].shape == (n, dims)
                  and np.isfinite(t["linear"]).all() and ids.ndim == 1
                  and with_id.shape == ids.shape and (np.diff(ids) > 0).all()
                  and (with_id >= 1).all())
            if ok:
                linear = LinearPart(FragmentTable(ids.astype(np.int64), with_id.astype(np.int64)),
                                    desc_mean, desc_std, weight)
                train_linear = torch.from_numpy(np.ascontiguousarray(t["linear"], np.float32))
        if not ok:
            raise KernelError(f"{d}: surrogate arrays do not fit together (alpha "
                              f"{alpha.shape}, {n} molecules, {m} objectives)")
        train = Counts(indptr.astype(np.int64), t["bits"].astype(np.int32),
                       t["counts"].astype(np.uint8), np.diff(indptr) > 0)
        info = {k: v for k, v in config.items() if k not in ("normalization", "descriptors")}
        return cls(names, train, alpha, mean, std, info, linear, train_linear)


# -- fitting ---------------------------------------------------------------------------------


@torch.no_grad()
def fit_kernel(train: Molecules, y: np.ndarray, names: list[str], val: Molecules,
               val_y: np.ndarray, cfg: KernelConfig | None = None,
               validation_source: str = "validation split", bar: tqdm | None = None
               ) -> KernelSurrogate:
    """Fit the kernel ridge on the parsed molecules of ``train`` with values ``y`` [N, M] and
    score it on ``val`` / ``val_y`` (R², MAE per objective, in ``info``). More than
    :data:`MAX_MOLECULES` molecules: a seeded sample of that many. With
    ``cfg.descriptor_weight`` s > 0 the kernel is MinMax + the descriptors' linear kernel
    (:class:`LinearPart`, its fragment table counted on the molecules used).

    The same data and seed give the same surrogate (on one machine). Raises KernelError for
    fewer than MIN_TRAIN training or MIN_VALIDATION validation molecules, or non-finite values.
    ``bar``, if given, advances by :func:`fit_work` (its total is set to what is left).
    """
    cfg = cfg or KernelConfig()
    if not cfg.descriptor_weight >= 0:
        raise KernelError(f"descriptor_weight must be >= 0, got {cfg.descriptor_weight}")
    y = np.asarray(y, dtype=np.float64).reshape(len(train), len(names))
    val_y = np.asarray(val_y, dtype=np.float64).reshape(len(val), len(names))
    rows, val_rows = np.flatnonzero(train.ok), np.flatnonzero(val.ok)
    if len(rows) < MIN_TRAIN:
        raise KernelError(f"a surrogate needs at least {MIN_TRAIN} training molecules, got "
                          f"{len(rows)}")
    if len(val_rows) < MIN_VALIDATION:
        raise KernelError(f"a surrogate needs at least {MIN_VALIDATION} validation molecules, "
                          f"got {len(val_rows)}")
    if not (np.isfinite(y[rows]).all() and np.isfinite(val_y[val_rows]).all()):
        raise KernelError("a surrogate's training value is not finite")
    t0 = time.perf_counter()
    if len(rows) > MAX_MOLECULES:
        rng = np.random.default_rng(cfg.seed)
        rows = np.sort(rng.choice(rows, MAX_MOLECULES, replace=False))
    train, y = train.take(rows), y[rows]
    if bar is not None:
        bar.total = bar.n + fit_work(len(rows), len(val_rows))
    mean, std = y.mean(0), y.std(0)
    std = np.where(std > 1e-12, std, 1.0)  # a constant column: predict its mean
    z = torch.from_numpy((y - mean) / std).float()  # [N, M]
    linear = u = None
    if cfg.descriptor_weight > 0:
        linear, u = LinearPart.fit(train.skeletons, cfg.descriptor_weight)  # u [N, D]
    _stage(bar, f"kernel {len(rows)} x {len(rows)}")
    gram = minmax_kernel(train.counts, train.counts, bar=bar)  # [N, N]
    _stage(bar, "factorising it")
    alpha = solve_dual(gram, z, u, cfg.ridge)
    del gram
    if bar is not None:
        bar.update(len(rows) ** 3 / 3 / CHOLESKY_FLOPS_PER_UNIT)
    surrogate = KernelSurrogate(names, train.counts, alpha.numpy(), mean, std,
                                linear=linear, train_linear=u)
    val = val.take(val_rows)
    _stage(bar, "validation")
    pred = surrogate.predict_molecules(val)
    if bar is not None:  # the validation kernel, at once: predict_molecules draws no bar
        bar.update(len(val_rows) * len(rows) / KERNEL_PAIRS_PER_UNIT)
    surrogate.info = {"fit": asdict(cfg), "fit_seconds": round(time.perf_counter() - t0, 2),
                      "training_molecules": int(len(rows)),
                      "validation": {**metrics(val_y[val_rows], pred, names),
                                     "molecules": int(len(val_rows)),
                                     "source": validation_source}}
    return surrogate


@torch.no_grad()
def solve_dual(gram: torch.Tensor, z: torch.Tensor, u: torch.Tensor | None, ridge: float
               ) -> torch.Tensor:
    """The dual weights α [N, M] float64 of (K + U Uᵀ + λI) α = z, with K [N, N] float32
    ``gram`` (overwritten: K + λI, then its Cholesky factor), z [N, M] float32 and U [N, D]
    float32 ``u`` (None: no linear part). KernelError if K + λI is not positive definite."""
    gram.diagonal().add_(ridge)
    # Factorised in place, A = K + λI = L Lᵀ, with no second [N, N]: the symmetric matrix's
    # transpose is column-major, as LAPACK wants it (the matrix itself would be copied), and
    # two triangular solves (cholesky_solve copies its factor).
    col_major = gram.mT
    chol, info = torch.linalg.cholesky_ex(col_major, out=(col_major,
                                                          torch.empty((), dtype=torch.int32)))
    if int(info) != 0:  # λ > 0 keeps K + λI positive definite; float32 rounding might not
        raise KernelError(f"the surrogate's kernel matrix is not positive definite (ridge "
                          f"{ridge}); raise KernelConfig.ridge")
    rhs = z if u is None else torch.cat([z, u], 1)  # [N, M + D]
    half = torch.linalg.solve_triangular(chol, rhs, upper=False)
    solved = torch.linalg.solve_triangular(chol.mT, half, upper=True).double()  # A⁻¹ rhs
    alpha = solved[:, :z.shape[1]]  # [N, M] A⁻¹ z
    if u is None:
        return alpha
    # Woodbury, with the linear part's low rank D: (A + U Uᵀ)⁻¹ z =
    # A⁻¹z − A⁻¹U (I + Uᵀ A⁻¹ U)⁻¹ Uᵀ A⁻¹ z, all of it [N, D] or [D, D]
    a_u, u64 = solved[:, z.shape[1]:], u.double()  # [N, D]
    inner = torch.eye(u.shape[1], dtype=torch.float64) + u64.T @ a_u  # [D, D]
    return alpha - a_u @ torch.linalg.solve(inner, u64.T @ alpha)
