"""What generation writes: the compound table (CSV, SDF), a molecule grid and a calibration
plot (PNG), each written atomically.

One prediction per measured objective. A measured objective (an assay column) is not
observable during generation, so its achieved value stays blank; a model may carry two
regressors that predict it: the surrogate (``dt.surrogates``, kernel ridge, fitted by
``train.py`` on every objective; ``--rerank`` chooses the compounds by it) and the learned
proxy of a ``--proxy`` dataset (``dt.mdp.proxy``, a ridge ensemble, which decremented the
return-to-go during the rollouts). The table and the summary report ONE of them per
objective, :func:`measured_predictions`: the one of higher validation R² for that objective
(each saved its own, on the validation split), the surrogate on a tie or where neither
recorded one. The kernel surrogate had the higher held-out R² on every task measured
(``dt.surrogates.kernel``), so it is the usual choice; the R² rule keeps a dataset where the
proxy predicts better from being reported by the worse model. Where the screen chose the
compounds, the surrogate's prediction is the one it chose them by: it leans towards the
target (the best of k predictions), so an independent measurement is what tests it.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from dataclasses import dataclass

import numpy as np

from dt.chem.molecules import to_mol
from dt.utils.files import write_atomic, write_text_atomic
from dt.chem.metrics import is_novel
from dt.chem.scores import describe
from dt.generate.policy import Policy
from dt.mdp.proxy import DOMAIN_THRESHOLD
from dt.generate.rollout import Rollout
from dt.surrogates.kernel import featurize, minmax_kernel


@dataclass
class Prediction:
    """One regressor's prediction of one measured objective for each of N compounds."""

    name: str  # the objective
    source: str  # "surrogate" or "proxy": the regressor it came from
    value: np.ndarray  # [N] in the objective's units (NaN: no molecule)
    sd: np.ndarray  # [N] its spread: the kernel's posterior sd, or the ensemble's sd
    similarity: np.ndarray  # [N] largest similarity to the regressor's training molecules
    r2: float | None  # the regressor's validation R² for this objective
    other: tuple[str, float | None] | None = None  # the regressor not chosen and its R²

    @property
    def in_domain(self) -> np.ndarray:
        """[N] 1.0 where the similarity is at least DOMAIN_THRESHOLD, 0.0 below, NaN without
        a molecule."""
        return np.where(np.isnan(self.similarity), np.nan,
                        (np.nan_to_num(self.similarity, nan=-1.0) >= DOMAIN_THRESHOLD) * 1.0)


def _r2(model, name: str) -> float | None:
    value = model.validation.get("r2", {}).get(name)
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _surrogate_similarity(surrogate, smiles: list[str]) -> np.ndarray:
    """[N] the largest MinMax similarity (the kernel's own, Tanimoto on count fingerprints) to
    the surrogate's training molecules; NaN for a blank or unparseable SMILES."""
    mols = featurize(smiles)
    if not len(smiles):
        return np.zeros(0)
    sim = minmax_kernel(mols.counts, surrogate.train).max(1).values.double().numpy()  # [N]
    sim[~mols.ok] = np.nan
    return sim


def measured_predictions(policy: Policy, results: list[Rollout]) -> list[Prediction]:
    """The one :class:`Prediction` of each measured objective that a regressor of the model
    predicts (module docstring: the surrogate or the proxy, by validation R²), in the order of
    ``policy.measured_names``; none for an objective neither predicts. The surrogate's values
    are those the screen kept each compound by, where it ran (``Rollout.predicted``)."""
    smiles = [r.smiles for r in results]
    out = []
    for name in policy.measured_names:
        models = [(src, m) for src, m in (("surrogate", policy.surrogate),
                                          ("proxy", policy.proxy))
                  if m is not None and name in m.names]
        if not models:
            continue
        # the first of the highest R²: the surrogate on a tie or where neither has one
        src, model = max(models, key=lambda sm: -math.inf if _r2(sm[1], name) is None
                         else _r2(sm[1], name))
        j = model.names.index(name)
        if src == "surrogate":
            if results and all(r.predicted is not None for r in results):
                value = np.array([r.predicted[j] for r in results], dtype=np.float64)
                sd = np.array([np.nan if r.predicted_sd is None else r.predicted_sd[j]
                               for r in results], dtype=np.float64)
            else:
                pred, spread = model.predict(smiles)  # [N, K]
                value, sd = pred[:, j], spread[:, j]
            similarity = _surrogate_similarity(model, smiles)
        else:
            pred, spread = model.predict(smiles)  # [N, M]
            value, sd, similarity = pred[:, j], spread[:, j], model.similarity(smiles)
        other = next(((s, _r2(m, name)) for s, m in models if s != src), None)
        out.append(Prediction(name, src, value, sd, similarity, _r2(model, name), other))
    return out


def prediction_line(policy: Policy, p: Prediction, target: float) -> str:
    """The summary's line for a measured objective predicted by ``p``: the target, the mean
    and spread of the predictions across the compounds, which regressor (and both R²s), its
    mean sd, the share in its domain, and what the rollouts did with the return-to-go."""
    rtg = ("decremented by the proxy's predictions" if policy.proxy is not None
           and p.name in policy.proxy.names else "held")
    r2 = "no validation R²" if p.r2 is None else f"validation R² {p.r2:.2f}"
    if p.other is not None:
        r2 += (f"; the {p.other[0]}'s " + ("none" if p.other[1] is None
                                            else f"{p.other[1]:.2f}"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no molecule at all: NaN
        return (f"{p.name}: unmeasured (target {target:g}; predicted {np.nanmean(p.value):.3f} "
                f"± {np.nanstd(p.value):.3f} across the compounds by the {p.source} [{r2}], "
                f"mean sd {np.nanmean(p.sd):.3f}, {np.nanmean(p.in_domain):.0%} in the "
                f"{p.source}'s domain; the return-to-go was {rtg})")


def _number(v) -> float | str:
    return round(float(v), 4) if v == v else ""


def compound_rows(policy: Policy, results: list[Rollout], training: np.ndarray | None
                  ) -> list[dict]:
    """One table row per compound: SMILES, target and achieved values per objective, RDKit
    descriptors, novelty against ``training`` hashes (blank when None), steps, stopped and
    the least likely step's log-likelihood.

    A measured objective's achieved value is blank (generation cannot observe it), and a
    column ``unmeasured`` names those objectives (";"-separated); it is there only for a
    model with a measured objective, so other tables keep their columns. Each measured
    objective a regressor of the model predicts gets ONE prediction (module docstring,
    :func:`measured_predictions`): ``<name>_predicted``, ``<name>_predicted_sd`` (its spread)
    and ``<name>_in_domain`` (the largest similarity to that regressor's training molecules
    is at least ``dt.mdp.proxy.DOMAIN_THRESHOLD``); blank for an empty SMILES. With the
    screen (``--rerank``), a computed objective also gets ``surrogate_<name>`` and
    ``surrogate_<name>_sd``, the prediction its compound was kept by, beside the achieved
    value."""
    names = policy.names
    unmeasured = policy.measured_names
    novel = is_novel([r.smiles for r in results], training) if training is not None else None
    predictions = measured_predictions(policy, results) if unmeasured else []
    rows = []
    for i, r in enumerate(results):
        row = {"smiles": r.smiles}
        for j, n in enumerate(names):
            row[f"target_{n}"] = round(float(r.target[j]), 4)
        for j, n in enumerate(names):
            row[n] = "" if n in unmeasured else round(float(r.achieved[j]), 4)
        if unmeasured:
            row["unmeasured"] = ";".join(unmeasured)
        for p in predictions:
            row[f"{p.name}_predicted"] = _number(p.value[i])
            row[f"{p.name}_predicted_sd"] = _number(p.sd[i])
            inside = p.in_domain[i]
            row[f"{p.name}_in_domain"] = bool(inside) if inside == inside else ""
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
                if n in unmeasured:  # its one prediction is <name>_predicted above
                    continue
                for key, v in ((f"surrogate_{n}", r.predicted[j]), (f"surrogate_{n}_sd", sd[j])):
                    row[key] = _number(v)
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

    # Into memory first: RDKit's SDWriter on a path ignores failed writes (a full disk gave
    # a truncated file and no error); the text is then written atomically, and any OSError
    # is raised.
    text = io.StringIO()
    w = Chem.SDWriter(text)
    for row in rows:
        mol = to_mol(row["smiles"])
        if mol is None:
            continue
        for k, v in row.items():
            if k != "smiles":
                mol.SetProp(k, str(v))
        w.write(mol)
    w.close()
    write_text_atomic(path, text.getvalue())


GRID_CELL = (300, 240)  # one molecule's drawing, pixels
GRID_FONT = 15  # the labels' font size, pixels: readable at 100%; the title's is 20
GRID_PROPERTIES = (("mw", "MW", ".0f"), ("logp", "logP", ".2f"), ("sa", "SA", ".2f"))


def _font(size: int):
    """DejaVu Sans at ``size`` px (it has ±, ², …), else Pillow's own scalable font."""
    from PIL import ImageFont

    for path in ("DejaVuSans.ttf", "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"):
        try:
            return ImageFont.truetype(path, size)
        except OSError:
            continue
    try:
        import matplotlib

        return ImageFont.truetype(f"{matplotlib.get_data_path()}/fonts/ttf/DejaVuSans.ttf", size)
    except (ImportError, OSError):
        pass
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one size
        return ImageFont.load_default()


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def grid_compounds(rows: list[dict], names: list[str], n: int = 12
                   ) -> tuple[list[tuple[int, dict]], str | None]:
    """The compounds a grid shows and the column they span: (table index, row) pairs and the
    column's name (None: table order). Distinct molecules (a SMILES once, at its first row)
    at ``n`` evenly spaced quantiles of the first objective the table has a value for (a
    measured one's ``<name>_predicted``, else a prior's ``qed``), lowest first, so that the
    grid shows the range of what came out rather than n near-identical compounds."""
    seen, distinct = set(), []
    for i, r in enumerate(rows):
        if r["smiles"] and r["smiles"] not in seen:
            seen.add(r["smiles"])
            distinct.append((i, r))
    keys = [k for name in names for k in (name, f"{name}_predicted")] if names else ["qed"]
    key = next((k for k in keys if any(_finite(r.get(k)) for _, r in distinct)), None)
    if key is None:
        return distinct[:n], None
    valued = sorted(((i, r) for i, r in distinct if _finite(r.get(key))),
                    key=lambda ir: (ir[1][key], ir[0]))
    if len(valued) <= n:
        return valued, key
    picks = np.round(np.linspace(0, len(valued) - 1, n)).astype(int)  # distinct: len > n
    return [valued[k] for k in picks], key


def _label_parts(r: dict, names: list[str]) -> tuple[list[list[str]], list[str]]:
    """(each objective's parts: achieved or predicted against the target, then a flag; the
    other properties' parts: MW, logP, SA where they are no objective) of a row's label."""
    goals = []
    for k in names:
        t = f"target {r[f'target_{k}']:g}"
        if _finite(r.get(k)):
            goals.append([f"{k} {r[k]:.3g} ({t})"])
        elif _finite(r.get(f"{k}_predicted")):
            sd = r.get(f"{k}_predicted_sd")
            spread = f" ± {sd:.2g}" if _finite(sd) else ""
            goals.append([f"{k} pred {r[f'{k}_predicted']:.3g}{spread} ({t})"]
                         + (["outside the model's domain"] if r.get(f"{k}_in_domain") is False else []))
        else:
            goals.append([f"{k} unmeasured ({t})"])
    if not names and _finite(r.get("qed")):  # a prior's compounds: their drug-likeness
        goals.append([f"QED {r['qed']:.2f}"])
    props = [f"{label} {r[key]:{fmt}}" for key, label, fmt in GRID_PROPERTIES
             if key not in names and _finite(r.get(key))]
    return goals, props


def _wrap(parts: list[str], font, width: float, sep: str = "  ") -> list[str]:
    """The parts packed into lines of at most ``width`` px; a part wider than a line is
    broken between its words."""
    lines: list[str] = []
    for part in parts:
        if lines and font.getlength(lines[-1] + sep + part) <= width:
            lines[-1] += sep + part
        elif font.getlength(part) <= width or " " not in part:
            lines.append(part)
        else:
            lines += _wrap(part.split(" "), font, width, " ")
    return lines


def _fit(text: str, font, width: float) -> str:
    """``text`` cut (with "…") to at most ``width`` px."""
    if font.getlength(text) <= width:
        return text
    while text and font.getlength(text + "…") > width:
        text = text[:-1]
    return text + "…"


def write_grid(path: str, rows: list[dict], names: list[str], n: int = 12) -> None:
    """A PNG grid of ``n`` compounds of the table spanning its range (:func:`grid_compounds`),
    each labelled with its row as a spreadsheet numbers the CSV (the header is row 1, the
    first compound row 2), its achieved value against the target for each objective (a
    measured one's prediction ± its spread, or "unmeasured"), its MW, logP and SA, and its
    SMILES; written atomically."""
    from PIL import Image, ImageDraw
    from rdkit.Chem import Draw

    picked, key = grid_compounds(rows, names, n)
    font, title_font = _font(GRID_FONT), _font(20)
    cell_w, cell_h = GRID_CELL
    text_w = cell_w - 12
    labels = []
    for i, r in picked:
        goals, props = _label_parts(r, names)
        lines = [line for parts in goals for line in _wrap(parts, font, text_w, ", ")]
        lines += _wrap([f"row {i + 2}", *props], font, text_w)
        labels.append([*lines, _fit(r["smiles"], font, text_w)])
    line_h = GRID_FONT + 4
    label_h = line_h * max((len(x) for x in labels), default=0) + 8
    per_row = 4
    grid_rows = max(1, math.ceil(len(picked) / per_row))
    width = cell_w * min(per_row, max(1, len(picked)))
    width = max(width, 2 * cell_w)  # room for the title
    if key is None:
        title = f"molDT: the first {len(picked)} of {len(rows)} compounds, in table order"
    else:
        what = key.removesuffix("_predicted")
        how = "predicted" if key.endswith("_predicted") else "achieved"
        values = [r[key] for _, r in picked]
        targets = {r.get(f"target_{what}") for _, r in picked}
        aim = f" (target {targets.pop():g})" if len(targets) == 1 and what in names else ""
        title = (f"molDT: {len(picked)} of {len(rows)} compounds spanning the {how} {what}, "
                 f"{min(values):.3g} to {max(values):.3g}{aim}, lowest first")
    note = ("row: the compound's row of the CSV as a spreadsheet shows it (the header is row 1)"
            + ("; pred: predicted (not measured) ± its sd" if any(
                f"{k}_predicted" in r for k in names for _, r in picked[:1]) else ""))
    top = 60
    img = Image.new("RGB", (width, top + grid_rows * (cell_h + label_h)), "white")
    draw = ImageDraw.Draw(img)
    draw.text((10, 8), _fit(title, title_font, width - 20), fill="black", font=title_font)
    draw.text((10, 36), _fit(note, font, width - 20), fill=(90, 90, 90), font=font)
    for c, ((_, r), lines) in enumerate(zip(picked, labels)):
        x, y = (c % per_row) * cell_w, top + (c // per_row) * (cell_h + label_h)
        mol = to_mol(r["smiles"])
        if mol is not None:
            img.paste(Draw.MolToImage(mol, size=GRID_CELL), (x, y))
        for k, line in enumerate(lines):
            colour = (90, 90, 90) if k == len(lines) - 1 else "black"  # the SMILES in grey
            draw.text((x + 6, y + cell_h + 2 + k * line_h), line, fill=colour, font=font)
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
