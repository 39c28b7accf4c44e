"""What generation writes: the compound table (CSV, SDF), a molecule grid and a calibration
plot (PNG), each written atomically."""

from __future__ import annotations

import csv

import numpy as np

from dt.chem.molecules import to_mol
from dt.utils.files import write_atomic
from dt.chem.metrics import is_novel
from dt.chem.scores import describe
from dt.generate.policy import Policy
from dt.mdp.proxy import DOMAIN_THRESHOLD
from dt.generate.rollout import Rollout


def compound_rows(policy: Policy, results: list[Rollout], training: np.ndarray | None
                  ) -> list[dict]:
    """One table row per compound: SMILES, target and achieved values per objective, RDKit
    descriptors, novelty against ``training`` hashes (blank when None), steps, stopped and
    the least likely step's log-likelihood.

    A measured objective's achieved value is blank (generation cannot observe it), and a
    column ``unmeasured`` names those objectives (";"-separated); it is there only for a
    model with a measured objective, so other tables keep their columns. A model with a
    learned proxy (``policy.proxy``) adds, per measured objective, ``<name>_predicted`` and
    ``<name>_spread`` (the ensemble's standard deviation), then ``proxy_similarity`` (the
    largest Tanimoto to the proxy's training molecules) and ``proxy_in_domain`` (it is at
    least ``dt.mdp.proxy.DOMAIN_THRESHOLD``); blank for an empty SMILES."""
    names = policy.names
    unmeasured = policy.measured_names
    novel = is_novel([r.smiles for r in results], training) if training is not None else None
    proxy = policy.proxy if unmeasured else None
    if proxy is not None:  # [N, M] predictions and spreads, [N] similarities, NaN: no molecule
        smiles = [r.smiles for r in results]
        predicted, spread = proxy.predict(smiles)
        similarity = proxy.similarity(smiles)
    rows = []
    for i, r in enumerate(results):
        row = {"smiles": r.smiles}
        for j, n in enumerate(names):
            row[f"target_{n}"] = round(float(r.target[j]), 4)
        for j, n in enumerate(names):
            row[n] = "" if n in unmeasured else round(float(r.achieved[j]), 4)
        if unmeasured:
            row["unmeasured"] = ";".join(unmeasured)
        if proxy is not None:
            for j, n in enumerate(proxy.names):
                for key, v in ((f"{n}_predicted", predicted[i, j]), (f"{n}_spread", spread[i, j])):
                    row[key] = round(float(v), 4) if v == v else ""
            sim = similarity[i]
            row["proxy_similarity"] = round(float(sim), 4) if sim == sim else ""
            row["proxy_in_domain"] = bool(sim >= DOMAIN_THRESHOLD) if sim == sim else ""
        for key, v in describe(r.smiles).items():
            if key not in names:  # an objective column already holds the same value
                row[key] = round(float(v), 4)
        row["novel"] = "" if novel is None else bool(novel[i])
        row["steps"] = r.steps
        row["stopped"] = r.stopped
        row["min_step_loglik"] = round(r.min_step_loglik, 3)
        if r.predicted is not None:  # --rerank: the surrogate's prediction it was kept by
            sd = r.predicted_sd if r.predicted_sd is not None else np.full(len(names), np.nan)
            for j, n in enumerate(names):
                for key, v in ((f"surrogate_{n}", r.predicted[j]), (f"surrogate_{n}_sd", sd[j])):
                    row[key] = round(float(v), 4) if v == v else ""
        rows.append(row)
    return rows


def write_csv(path: str, rows: list[dict], columns: list[str] | None = None) -> None:
    """The rows as CSV, written atomically. The header is ``columns`` (then written even with
    no rows), else the first row's keys (then nothing is written for no rows)."""
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns if columns is not None else list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    if rows or columns is not None:
        write_atomic(path, write)


def write_sdf(path: str, rows: list[dict]) -> None:
    """The compounds as SDF, every other column a property; written atomically."""
    from rdkit import Chem

    def write(tmp):
        w = Chem.SDWriter(tmp)
        for row in rows:
            mol = to_mol(row["smiles"])
            if mol is None:
                continue
            for k, v in row.items():
                if k != "smiles":
                    mol.SetProp(k, str(v))
            w.write(mol)
        w.close()
    write_atomic(path, write)


def write_grid(path: str, rows: list[dict], names: list[str], n: int = 12) -> None:
    """The ``n`` compounds closest to the target (a prior's: the first ``n``), each labelled
    with its row in the table, its SMILES, target and achieved values, under a title.
    Closeness counts only achieved values the table has (a measured objective's is blank:
    its label says "unmeasured"; with no achieved value at all the order is the table's)."""
    from PIL import Image, ImageDraw, ImageFont
    from rdkit.Chem import Draw

    known = [k for k in names if not rows or rows[0][k] != ""]  # blank: a measured objective

    def err(row):
        return sum(abs(row[k] - row[f"target_{k}"]) for k in known)

    def value(r: dict, k: str) -> str:
        return "unmeasured" if r[k] == "" else f"{r[k]:.2f}"
    indexed = [(i, r) for i, r in enumerate(rows) if r["smiles"]]
    top = sorted(indexed, key=lambda ir: err(ir[1]))[:n]
    mols = [to_mol(r["smiles"]) for _, r in top]

    def legend(i: int, r: dict) -> str:
        smi = r["smiles"] if len(r["smiles"]) <= 38 else r["smiles"][:35] + "..."
        if names:
            values = ", ".join(f"{k} {value(r, k)} (target {r[f'target_{k}']:g})" for k in names)
        else:  # a prior's compounds: their drug-likeness
            values = f"qed {r['qed']:.2f}, sa {r['sa']:.2f}"
        return f"row {i}: {values}\n{smi}"
    grid = Draw.MolsToGridImage(mols, molsPerRow=4, subImgSize=(300, 240),
                                legends=[legend(i, r) for i, r in top])
    if known:
        title = f"molDT: the {len(top)} of {len(rows)} compounds closest to the target"
    elif names:
        title = f"molDT: the first {len(top)} of {len(rows)} compounds (objectives unmeasured)"
    else:
        title = f"molDT: the first {len(top)} of {len(rows)} compounds (a prior)"
    img = Image.new("RGB", (grid.width, grid.height + 36), "white")
    img.paste(grid, (0, 36))
    try:
        font = ImageFont.load_default(size=20)
    except TypeError:  # Pillow < 10.1 has one size
        font = ImageFont.load_default()
    ImageDraw.Draw(img).text((10, 8), title, fill="black", font=font)
    write_atomic(path, lambda tmp: img.save(tmp, format="PNG"))


def plot_calibration(path: str, policy: Policy, targets: np.ndarray, achieved: np.ndarray,
                     table: list[dict]) -> None:
    """PNG of achieved against target for the first objective: every compound, the mean ± sd
    per target (``table`` rows of ``metrics.calibration_table``), the diagonal and the
    training p05-p95 band; written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = policy.names[0]
    fig, ax = plt.subplots(figsize=(5.5, 5), dpi=120)
    ax.scatter(targets + np.random.default_rng(0).normal(0, 0.004 * np.ptp(targets), len(targets)),
               achieved, s=4, alpha=0.25, label="compounds")
    ax.errorbar([r["target"] for r in table], [r["mean"] for r in table],
                yerr=[r["sd"] for r in table], fmt="o-", color="C1", label="mean ± sd")
    lo = min(np.nanmin(achieved), targets.min())
    hi = max(np.nanmax(achieved), targets.max())
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="achieved = target")
    q = policy.return_range().get(name, {})
    if q:
        ax.axhspan(q["p05"], q["p95"], color="grey", alpha=0.12, label="training p05-p95")
        ax.axhline(q["p50"], color="grey", lw=0.8)
    ax.set_xlabel(f"target {name}")
    ax.set_ylabel(f"achieved {name}")
    ax.set_title("molDT calibration")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
