"""Values measured with the input molecules (``--objective column=NAME``): checking them as
rows stream past, averaging a molecule's duplicate rows, and their section of the card."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from dt.data.corpus import BuildError, input_format, parse_value, sdf_properties
from dt.mdp.objectives import Measured, ObjectiveSet

FLOAT32_MAX = float(np.finfo(np.float32).max)  # the model holds returns in float32


class MeasuredValues:
    """The measured values of each input row, checked as the rows stream by (in the main
    process, before any worker sees them): a row whose value is missing or not a number is
    skipped by ``skip(reason, example)``; the others go on as (SMILES, values) with the values
    as floats. It counts, per column, the rows with a number (and keeps a few texts that are
    not), so that a column that is absent or never numeric stops the build (:meth:`check`)."""

    def __init__(self, objectives: list[Measured], skip: Callable[[str, str], None]) -> None:
        self.objectives, self.skip = objectives, skip
        self.numeric = [0] * len(objectives)  # rows with a number in the cell
        self.texts: list[list[str]] = [[] for _ in objectives]  # a few non-numbers, for errors

    def __call__(self, records: Iterator[tuple]) -> Iterator[tuple[str | None, tuple]]:
        """(SMILES, values) for each usable record; BuildError for a value beyond float32,
        which would make every return-to-go infinite and the training loss NaN."""
        for record, (smi, raw) in enumerate(records, start=1):
            if not smi:  # no molecule at all: the SMILES's reason (empty, unparseable) wins
                yield smi, ()
                continue
            values, reason = [], None
            for j, (o, text) in enumerate(zip(self.objectives, raw)):
                try:
                    v = parse_value(text)
                except ValueError:
                    if len(self.texts[j]) < 3:
                        self.texts[j].append(text.strip())
                    reason = reason or (f"{o.name} not a number", f"{smi} ({o.column}={text!r})")
                    continue
                if v != v:  # NaN: missing
                    reason = reason or (f"missing {o.name}", smi)
                    continue
                if abs(v) > FLOAT32_MAX:
                    raise BuildError(f"record {record} ({smi}): {o.column} = {v:.4g} is "
                                     f"beyond what the model can represent (|value| > "
                                     f"{FLOAT32_MAX:.3g}); correct or remove it")
                self.numeric[j] += 1
                values.append(v)
            if reason is not None:
                self.skip(*reason)
            else:
                yield smi, tuple(values)

    def check(self, path: str, rows: int) -> None:
        """BuildError for a column with no number in any of the ``rows`` rows read."""
        for j, o in enumerate(self.objectives):
            if self.numeric[j]:
                continue
            name = Path(path).name
            if self.texts[j]:
                raise BuildError(f"{name}: column {o.column!r} is never numeric (e.g. "
                                 f"{', '.join(repr(t) for t in self.texts[j])}; {rows} rows "
                                 "read)")
            if input_format(path) == ".sdf":
                props = sdf_properties(path)
                raise BuildError(f"{name}: no record has property {o.column!r} for "
                                 f"column={o.column} (properties: "
                                 f"{', '.join(props) if props else 'none'})")
            raise BuildError(f"{name}: column {o.column!r} is empty ({rows} rows read)")


def average_duplicates(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                      dict]:
    """Merge the rows of one molecule: ``keys`` [N] identify molecules (hashes of canonical
    SMILES), ``values`` [N, M] are their measured values, in input order.

    Returns ``keep`` [N] bool (True on the first row of each molecule), ``mean`` [N, M] (on
    every row, the mean over its molecule's rows; exactly the value where they agree) and
    the counts {"rows": rows merged into an earlier one, "molecules": molecules with several
    rows, "differing": those whose rows' values differ}.
    """
    n, m = values.shape
    _, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True,
                                          return_counts=True)
    inverse = inverse.reshape(-1)
    g = len(counts)
    sums, lo, hi = np.zeros((g, m)), np.full((g, m), np.inf), np.full((g, m), -np.inf)
    np.add.at(sums, inverse, values)
    np.minimum.at(lo, inverse, values)
    np.maximum.at(hi, inverse, values)
    # where the rows agree, their value itself: a sum's rounding must not move it
    mean = np.where(lo == hi, lo, sums / counts[:, None])
    keep = np.zeros(n, dtype=bool)
    keep[first] = True
    differing = ((lo != hi).any(1) & (counts > 1)).sum()
    return keep, mean[inverse], {"rows": int(n - g), "molecules": int((counts > 1).sum()),
                                 "differing": int(differing)}


def measured_card(cfg: Any, objectives: ObjectiveSet, summary: Any) -> list[str]:
    """The card's lines on measured objectives: source, direction, units, range, duplicates
    ([] when there is none)."""
    measured = objectives.measured_objectives
    if not measured:
        return []
    source = "SDF property" if input_format(cfg.input) == ".sdf" else "CSV column"
    proxy = getattr(summary, "proxy", None) or {}
    if proxy:
        about = ["A measured value is known only for a whole molecule; a learned proxy p "
                 "(below) predicts it", "for every state: step t's reward is p(s_{t+1}) - "
                 "p(s_t) with p(empty) = 0, and the STOP step's is", "the value - p(s_T), so "
                 "the rewards still sum to the value. Generation decrements the", "return-to-go"
                 " by the proxy's predicted change."]
    else:
        about = ["A measured value is known only for a whole molecule: its reward is 0 on "
                 "every step but", "the last (STOP), which gets the value, so its return-to-go "
                 "is the value on every step.", "Generation without a proxy cannot observe it: "
                 "it holds its return-to-go at the target."]
    lines = ["", "## Measured objectives (read from the input, not computed)", "", *about, "",
             "| objective | source | better | units | min | p50 | max |",
             "|---|---|---|---|---|---|---|"]
    for o in measured:
        q = summary.returns.get(o.name, {})
        lines.append(f"| {o.name} | {source} `{o.column}` | {o.direction} | {o.units or '-'} | "
                     f"{q.get('min')} | {q.get('p50')} | {q.get('max')} |")
    d = summary.duplicates
    lines += ["", "Rows whose value is missing or not a number are skipped, counted by reason "
              "under Rejected molecules.",
              f"Duplicate molecules (one canonical SMILES on several rows): {d.get('rows', 0)} "
              f"rows merged into {d.get('molecules', 0)} molecules, {d.get('differing', 0)} of "
              "them with differing values (averaged)."]
    return lines + proxy_card(proxy)


def proxy_card(proxy: dict) -> list[str]:
    """The card's lines on a learned proxy: model, training molecules, validation R² and MAE
    per objective, domain threshold ([] for none). ``proxy`` is what proxy.json records."""
    if not proxy:
        return []
    val, fit, domain = proxy.get("validation", {}), proxy.get("fit", {}), proxy.get("domain", {})
    lines = ["", "## Learned proxy (`proxy/`)", "",
             f"A bootstrap ensemble of {fit.get('members', '?')} ridge regressions (penalty "
             f"{fit.get('ridge', '?')}, seed {fit.get('seed', '?')}) over Morgan fingerprints "
             "(radius 2, 2048 bits),", f"fitted on "
             f"{proxy.get('training_molecules', '?')} training molecules and scored on "
             f"{val.get('molecules', '?')} molecules ({val.get('source', 'validation split')}):",
             "", "| objective | validation R² | validation MAE |", "|---|---|---|"]
    for name in proxy.get("objectives", []):
        lines.append(f"| {name} | {val.get('r2', {}).get(name)} | {val.get('mae', {}).get(name)} |")
    lines += ["", f"A generated compound whose largest Tanimoto similarity to these training "
              f"molecules is under {domain.get('threshold', '?')} is flagged as outside the "
              "proxy's domain.", "Files: `proxy/proxy.safetensors` (weights, training "
              "fingerprints) and `proxy/proxy.json`; loading them runs no code."]
    return lines
