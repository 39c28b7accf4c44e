"""Observations: reading a results file into the observation table, the rules a measured
value must meet, and taking observations back (``retract``).

A results file is a CSV (optionally gzipped, a byte-order mark dropped: ``dt.data.corpus``
reads it) or SDF with a SMILES column and every measured column of the objective. Per row:

* an invalid or missing SMILES, or no value in any measured column, skips the row (counted);
  text that is no number (">10", "active") is skipped likewise;
* a value training cannot use stops the whole file with a one-line WorkbenchError naming its
  row (as a spreadsheet numbers it: the header is row 1) or SDF record: one that is not finite
  ("inf", "1e999"), one beyond float32 (the model's precision), or one absurdly far from the
  column's other values (more than :data:`ABSURD_SPREADS` times their spread from their
  median: :func:`check_values`). One such value would otherwise end every later update with
  "training loss became nan".

A file is recognised by what it holds, not by its bytes: the hash of its parsed rows
(canonical SMILES and values, in any order) is the ``batch`` of its observations, so the same
results saved again (other line endings, another column order, re-sorted) add nothing.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from dt.campaign.state import OBSERVATIONS, RETRACTED, WorkbenchDir, WorkbenchError, now
from dt.chem.molecules import canonical_smiles
from dt.data.corpus import BuildError, input_format, open_text, parse_value, read_records
from dt.data.measured import FLOAT32_MAX
from dt.mdp.objectives import ObjectiveSet

# A value this many spreads from its column's median is a typo or a sentinel, not a
# measurement: assay values span a few orders of magnitude, and the spread has a floor of
# max(|median|, 1), so only numbers no assay gives (1e20 beside pIC50s of 7) are refused.
ABSURD_SPREADS = 1e6


@dataclass
class ObserveReport:
    """What ``observe`` did with a results file."""

    file: str
    round: int
    rows: int = 0
    accepted: int = 0
    suggested: int = 0
    unsuggested: int = 0
    repeats: int = 0
    skipped: dict = field(default_factory=dict)
    ignored_columns: list = field(default_factory=list)
    already_observed: bool = False


@dataclass
class RetractReport:
    """What ``retract`` took back."""

    observations: int
    molecules: int
    rounds: list


def csv_columns(path: Path) -> list[str] | None:
    """The header of a CSV file (optionally gzipped; a byte-order mark dropped, blank rows
    before it skipped), stripped; None for another format or an empty file."""
    if ".csv" not in [s.lower() for s in path.suffixes]:
        return None
    try:
        with open_text(path) as f:
            header = next((row for row in csv.reader(f) if any(c.strip() for c in row)), None)
    except (OSError, EOFError) as err:
        raise WorkbenchError(f"cannot read {path}: {err}") from None
    return None if header is None else [h.strip() for h in header]


def row_labels(path: Path, records: int) -> list[str]:
    """Where each of the ``records`` records of ``read_records(path)`` sits in the file, for a
    message: "row N" as a spreadsheet numbers a CSV's rows (the header is row 1; blank rows,
    which are no records, still count), "record N" in an SDF."""
    if input_format(path) == ".csv":
        try:
            with open_text(path) as f:  # a spreadsheet row is a CSV row, blank or not
                lines = [n for n, row in enumerate(csv.reader(f), 1)
                         if any(c.strip() for c in row)]
        except (OSError, EOFError):
            lines = []
        if len(lines) == records + 1:  # the header, then one line per record
            return [f"row {n}" for n in lines[1:]]
        return [f"data row {i + 1}" for i in range(records)]
    return [f"record {i + 1}" for i in range(records)]


def _cell_value(cell: str | None) -> tuple[float, str | None]:
    """(value, problem) of a measured cell: (NaN, None) when empty or missing, (NaN, "text")
    for text that is no number, (value, "not finite") for inf or an overflowing number."""
    try:
        value = parse_value(cell)
    except ValueError:
        try:
            value = float(cell)
        except (TypeError, ValueError):
            return math.nan, "text"
    if math.isinf(value):
        return value, "not finite"
    return value, None


def check_values(values: np.ndarray, reference: np.ndarray, labels: list[str],
                 column: str, hint: str) -> None:
    """WorkbenchError (one line, naming the first of them by ``labels`` and counting the
    others; ``hint`` says what to do) for any of ``values`` (one measured column, NaN where
    missing) that training cannot use: beyond float32, or more than ABSURD_SPREADS spreads
    from the median of ``reference`` (every value the update will train on, these included).
    The spread is 1.4826 MAD, at least max(|median|, 1): a column of equal values has none."""
    v = np.asarray(values, dtype=np.float64)
    big = np.flatnonzero(np.abs(v) > FLOAT32_MAX)
    ref = np.asarray(reference, dtype=np.float64)
    ref = ref[np.isfinite(ref) & (np.abs(ref) <= FLOAT32_MAX)]
    if len(big):
        i = int(big[0])
        why = f"is beyond what the model can represent (|value| > {FLOAT32_MAX:.3g})"
    else:
        median = float(np.median(ref)) if len(ref) else 0.0
        spread = max(1.4826 * float(np.median(np.abs(ref - median))) if len(ref) else 0.0,
                     abs(median), 1.0)
        big = np.flatnonzero(np.abs(v - median) > ABSURD_SPREADS * spread)
        if not len(big):
            return
        i = int(big[0])
        why = (f"is absurdly far from the other values of {column} (median {median:.4g}, "
               f"spread {spread:.3g})")
    more = f" ({len(big) - 1} more like it)" if len(big) > 1 else ""
    raise WorkbenchError(f"{labels[i]}: {column} = {v[i]:.4g} {why}{more}: {hint}")


def content_digest(rows: list[dict], columns: list[str]) -> str:
    """The hash of a results file's parsed rows (canonical SMILES and values, in any order)
    and its measured columns: the ``batch`` of its observations."""
    items = sorted(json.dumps([r["canonical"], *(repr(float(r[c])) for c in columns)])
                   for r in rows)
    return hashlib.sha256(json.dumps([columns, items]).encode()).hexdigest()[:16]


def import_file(wb: WorkbenchDir, path: str | os.PathLike, rnd: int, source: str,
                objectives: ObjectiveSet) -> ObserveReport:
    """Add the results in ``path`` to the observations of round ``rnd`` (see the module
    docstring). Caller holds the lock. WorkbenchError (one line) for a file that cannot be
    read, lacks a column, or holds a value training cannot use."""
    path = Path(path)
    columns = [m.column for m in objectives.measured_objectives]
    report = ObserveReport(file=str(path), round=rnd)
    header = csv_columns(path) if path.is_file() else None
    if header is not None:
        if "smiles" in [h.lower() for h in header]:
            missing = [c for c in columns if c not in header]
            if missing:
                raise WorkbenchError(f"{path.name}: no column {missing[0]!r}, a measured "
                                     f"objective of this workbench (columns: "
                                     f"{', '.join(header)})")
        report.ignored_columns = [h for h in header
                                  if h.lower() != "smiles" and h not in columns]
    try:
        records = list(read_records(path, columns))
        # the digest of the bytes, as workbenches before content digests recorded files
        byte_digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except BuildError as err:
        raise WorkbenchError(str(err)) from None
    except OSError as err:
        raise WorkbenchError(f"cannot read {path}: {err}") from None
    obs = wb.read_table(OBSERVATIONS)
    if _observed(obs, byte_digest, report):
        return report
    parsed = _parse(path, columns, records)
    report.rows = len(records)
    rows = parsed.rows
    for j, c in enumerate(columns):
        if parsed.numbers[j] == 0 and parsed.texts[j] is not None:
            raise WorkbenchError(f"{path.name}: column {c!r} holds no number (e.g. "
                                 f"{parsed.texts[j]!r}): it must be numeric")
    if not rows:
        raise WorkbenchError(f"{path.name}: no row with a valid SMILES and a value of "
                             f"{', '.join(columns)} ({report.rows} rows read)")
    digest = content_digest(rows, columns)
    if _observed(obs, digest, report):
        return report
    for c in columns:
        new = np.array([r[c] for r in rows], dtype=np.float64)
        old = obs[c].to_numpy(dtype=np.float64) if obs is not None and c in obs else np.zeros(0)
        check_values(new, np.concatenate([old, new]), parsed.where, c, "fix or remove the row")
    flags = append_observations(wb, rows, rnd, source=source, batch=digest)
    report.accepted = len(rows)
    report.suggested = int(flags["suggested"].sum())
    report.unsuggested = report.accepted - report.suggested
    report.repeats = int(flags["repeat"].sum())
    report.skipped = dict(parsed.skipped)
    return report


@dataclass
class _Parsed:
    """A results file's usable rows and what was skipped."""

    rows: list  # {"smiles", "canonical", column: value}
    where: list  # each row's place in the file, for a message
    skipped: Counter
    numbers: np.ndarray  # [columns] how many finite values each column holds
    texts: list  # [columns] the first cell of each column that is no number, or None


def _parse(path: Path, columns: list[str], records: list) -> _Parsed:
    """The rows of ``records`` (``read_records(path, columns)``) with a valid SMILES and a
    value; WorkbenchError naming the row of a value that is not finite."""
    out = _Parsed([], [], Counter(), np.zeros(len(columns), dtype=int), [None] * len(columns))
    for label, (smi, cells) in zip(row_labels(path, len(records)), records):
        values, text = [], []  # text: the columns whose cell is not a number
        for j, cell in enumerate(cells):
            v, problem = _cell_value(cell)
            if problem == "not finite":
                raise WorkbenchError(f"{path.name} {label}: {columns[j]} = {cell.strip()!r} "
                                     "is not a finite number: fix or remove the row")
            if problem == "text":
                out.texts[j] = out.texts[j] or cell
                text.append(columns[j])
            out.numbers[j] += math.isfinite(v)
            values.append(v)
        canonical = canonical_smiles(smi) if smi else None
        if canonical is None:
            out.skipped["invalid SMILES" if smi else "no SMILES"] += 1
        elif not any(math.isfinite(v) for v in values):
            out.skipped[f"{text[0]} not a number" if text else "no value"] += 1
        else:
            if text:  # several measured columns: the others' values are kept
                out.skipped[f"{text[0]} not a number (row kept)"] += 1
            out.rows.append({"smiles": smi, "canonical": canonical, **dict(zip(columns, values))})
            out.where.append(f"{path.name} {label}")
    return out


def _observed(obs: pd.DataFrame | None, digest: str, report: ObserveReport) -> bool:
    """Whether a file of this digest was observed; if so ``report`` says when."""
    if obs is None or "batch" not in obs or not (obs["batch"] == digest).any():
        return False
    report.already_observed = True
    report.round = int(obs.loc[obs["batch"] == digest, "round"].iloc[0])
    return True


def import_dataset(wb: WorkbenchDir, dataset: str, objectives: ObjectiveSet) -> None:
    """Round 0 from a molDT dataset: each molecule once, with its measured values (its
    return, which for a measured objective is its value). Caller holds the lock."""
    from dt.data.dataset import load_trajectories

    try:
        data = load_trajectories(dataset)
    except (BuildError, OSError) as err:
        raise WorkbenchError(str(err)) from None
    rows, seen = [], set()
    idx = [j for j, m in enumerate(objectives.measured()) if m]
    for split in (data.train, data.validation):
        if split is None:
            continue
        for smi, ret in zip(split.smiles, split.returns):
            if smi in seen:
                continue
            seen.add(smi)
            rows.append({"smiles": smi, "canonical": smi,
                         **{objectives.objectives[j].column: float(ret[j]) for j in idx}})
    for j in idx:
        c = objectives.objectives[j].column
        values = np.array([r[c] for r in rows], dtype=np.float64)
        check_values(values, values, [f"{dataset}: molecule {r['canonical']}" for r in rows],
                     c, "rebuild the dataset without it")
    append_observations(wb, rows, 0, source=f"dataset {dataset}", batch="dataset")


def append_observations(wb: WorkbenchDir, rows: list[dict], rnd: int, source: str, batch: str
                        ) -> pd.DataFrame:
    """Append rows (smiles, canonical, measured values) to the observation table with
    their flags; returns the new rows."""
    sug = wb.suggestions()
    first_round = (sug.groupby("canonical")["round"].min().to_dict() if len(sug) else {})
    obs = wb.read_table(OBSERVATIONS)
    seen = set(obs["canonical"]) if obs is not None else set()
    new = pd.DataFrame(rows)
    new["round"] = np.int64(rnd)
    new["suggested_round"] = [int(first_round.get(c, -1)) for c in new["canonical"]]
    new["suggested"] = new["suggested_round"] >= 0
    new["repeat"] = [c in seen for c in new["canonical"]]
    new["source"] = source
    new["batch"] = batch
    new["observed_at"] = now()
    wb.write_table(OBSERVATIONS, new if obs is None else pd.concat([obs, new], ignore_index=True))
    return new


def check_observations(obs: pd.DataFrame, columns: list[str], directory: Path) -> None:
    """WorkbenchError naming an observation training cannot use (one a workbench accepted
    before values were checked) and the retract command that takes it back."""
    labels = [f"the observation of {s} (round {r})" for s, r in zip(obs["canonical"], obs["round"])]
    for c in columns:
        values = obs[c].to_numpy(dtype=np.float64)
        check_values(values, values, labels, c, f"take it back with workbench.py retract --dir "
                     f"{directory} SMILES, then update again")


def retract(wb: WorkbenchDir, smiles: list[str] | None = None, file: str | None = None,
            rnd: int | None = None) -> RetractReport:
    """Take observations back: every observation of ``smiles`` (any SMILES of each
    compound), or every one that came from the results ``file`` (by its content, as observe
    recognises it), in round ``rnd`` only when given. They move to W/retracted.parquet (with
    the time), so the next update trains without them and nothing is lost. Caller holds the
    lock. WorkbenchError (nothing retracted) for an invalid SMILES, a compound or file with
    no observation."""
    if (smiles is None) == (file is None) or (smiles is not None and not smiles):
        raise WorkbenchError("retract needs SMILES to take back, or --file RESULTS")
    obs = wb.read_table(OBSERVATIONS)
    if obs is None or not len(obs):
        raise WorkbenchError(f"{wb.dir} has no observations to retract")
    in_round = obs["round"] == rnd if rnd is not None else pd.Series(True, index=obs.index)
    where = f" in round {rnd}" if rnd is not None else ""
    if smiles is not None:
        wanted = []
        for s in smiles:
            c = canonical_smiles(s)
            if c is None:
                raise WorkbenchError(f"invalid SMILES {s!r}: nothing retracted")
            if not (in_round & (obs["canonical"] == c)).any():
                raise WorkbenchError(f"no observation of {s}{where} in {wb.dir}: nothing "
                                     "retracted")
            wanted.append(c)
        mask = in_round & obs["canonical"].isin(wanted)
    else:
        digests = _file_digests(Path(file), wb.measured_columns())
        mask = in_round & obs["batch"].isin(digests)
        if not mask.any():
            raise WorkbenchError(f"no observation{where} came from {file} as it is now (a file "
                                 "edited since it was observed: retract its SMILES instead): "
                                 "nothing retracted")
    taken = obs[mask].assign(retracted_at=now())
    old = wb.read_table(RETRACTED)
    kept = taken if old is None else pd.concat([old, taken], ignore_index=True)
    # a retract killed between the two writes is rerun whole: keep each row once
    kept = kept.drop_duplicates(subset=[c for c in kept.columns if c != "retracted_at"])
    wb.write_table(RETRACTED, kept)  # first: a kill before the next write loses nothing
    wb.write_table(OBSERVATIONS, obs[~mask].reset_index(drop=True))
    return RetractReport(observations=int(mask.sum()), molecules=int(taken["canonical"].nunique()),
                         rounds=sorted(int(r) for r in taken["round"].unique()))


def _file_digests(path: Path, columns: list[str]) -> set[str]:
    """The batch digests a results file may have been observed under: its content digest and
    its bytes' (older workbenches). WorkbenchError if it cannot be read."""
    try:
        records = list(read_records(path, columns))
        digests = {hashlib.sha256(path.read_bytes()).hexdigest()[:16]}
    except BuildError as err:
        raise WorkbenchError(str(err)) from None
    except OSError as err:
        raise WorkbenchError(f"cannot read {path}: {err}") from None
    try:
        rows = _parse(path, columns, records).rows
    except WorkbenchError:  # a value no observe accepts: only its bytes can have been
        rows = []
    if rows:
        digests.add(content_digest(rows, columns))
    return digests
