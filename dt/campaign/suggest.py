"""Suggestions: a batch of new, diverse candidates from the current model, one round each.

``oversample`` x n rollouts at the target (default: the best value the model was trained
on, per objective in its direction), minus every molecule already suggested or observed
(canonical SMILES), then n picked for diversity (RDKit's MaxMinPicker on Morgan
fingerprints, r = 2, 2048 bits, seeded). The seed of a round is derived from the workbench
seed and the round, so the same seed and state give the same batch; the same request again
before anything was observed rewrites the same batch instead of starting a new round.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from dt.campaign.state import OBSERVATIONS, SUGGESTIONS, WorkbenchDir, WorkbenchError, note
from dt.chem.molecules import canonical_smiles, to_mol


def round_seed(seed: int, rnd: int) -> int:
    """One sampling seed per (workbench seed, round): rounds differ, reruns agree."""
    return (seed * 1_000_003 + rnd * 7919) % (2**31 - 1)


def suggest(wb: WorkbenchDir, state: dict, n: int, target: str | None, oversample: int,
            filters: str | None, progress: bool) -> list[dict]:
    """The rows of a new batch (recorded as a new round in W's tables and history), or of
    the last round's batch when it was asked the same and nothing was observed since.
    Caller holds the lock; WorkbenchError (one line) for a model or target that cannot be
    used."""
    from dt.generate.policy import Policy, SamplingError, parse_target

    try:
        policy = Policy.load(wb.model_dir)
        tgt = (default_target(policy) if target is None
               else parse_target(target, policy.names))
    except SamplingError as err:
        raise WorkbenchError(str(err)) from None
    sug = wb.suggestions()
    last = wb.last_round()
    seed = state["seed"]
    obs = wb.read_table(OBSERVATIONS)
    observed = obs is not None and bool((obs["round"] == last).any())
    if last > 0 and not observed and is_rerun(sug, last, n, tgt, seed, filters, policy.names):
        note(f"note: round {last} was suggested with the same request and nothing was "
             "observed since: rewriting its batch")
        return batch_rows(sug[sug["round"] == last])
    rnd = last + 1
    rows = new_batch(wb, policy, tgt, n, oversample, filters, rnd, round_seed(seed, rnd),
                     progress)
    table = pd.DataFrame([{**{k: r[k] for k in ("round", "rank", "smiles")},
                           "canonical": r["smiles"],
                           **{f"target_{k}": r[f"target_{k}"] for k in policy.names},
                           "seed": seed, "n": n, "filters": filters or "",
                           "qed": r.get("qed"), "sa": r.get("sa"),
                           "novel": r["novel"] if isinstance(r.get("novel"), bool) else None,
                           "batch_json": json.dumps(r, default=_plain)}
                          for r in rows])
    if len(table):
        wb.write_table(SUGGESTIONS, table if not len(sug) else pd.concat(
            [sug, table], ignore_index=True))
    wb.record(state, {"command": "suggest", "round": rnd, "n": len(rows),
                      "target": [float(x) for x in tgt]})
    return rows


def default_target(policy) -> np.ndarray:
    """The best value the model was trained on, per objective in its direction."""
    rng = policy.return_range()
    signs = policy.objectives.signs()
    out = []
    for name, s in zip(policy.names, signs):
        q = rng.get(name)
        if not q:
            raise WorkbenchError(f"the model has no return range for {name}: pass --target")
        out.append(q["max"] if s > 0 else q["min"])
    return np.array(out, dtype=np.float64)


def is_rerun(sug: pd.DataFrame, rnd: int, n: int, tgt: np.ndarray, seed: int,
             filters: str | None, names: list[str]) -> bool:
    """Whether round ``rnd`` asked the same, so a rerun rewrites its batch."""
    last = sug[sug["round"] == rnd]
    if not len(last):
        return False
    row = last.iloc[0]
    same_target = all(np.isclose(row.get(f"target_{k}", np.nan), t) for k, t in
                      zip(names, tgt))
    return bool(same_target and int(row["n"]) == n and int(row["seed"]) == seed
                and row["filters"] == (filters or ""))


def new_batch(wb: WorkbenchDir, policy, tgt: np.ndarray, n: int, oversample: int,
              filters: str | None, rnd: int, seed: int, progress: bool) -> list[dict]:
    """n rows of new candidates (generate.py's columns plus round and rank), fewer with a
    warning when the model gives too few new molecules."""
    from dt.data.dataset import load_training_molecules
    from dt.generate.outputs import compound_rows
    from dt.generate.policy import SamplingError
    from dt.generate.config import GenerationConfig
    from dt.generate.selection import Acceptance, draw
    from dt.mdp.scorer import Scorer, ScoringError

    obs, sug = wb.read_table(OBSERVATIONS), wb.suggestions()
    seen = set(sug["canonical"]) | (set(obs["canonical"]) if obs is not None else set())
    pool, keys = [], set()
    scorer = Scorer(policy.objectives, workers=0)
    try:
        accept = Acceptance(policy, filters=filters,
                            training=load_training_molecules(wb.model_dir))
        for attempt in range(3):  # more draws when too few new molecules come out
            cfg = GenerationConfig(seed=seed + 104_729 * attempt, batch_size=256)
            results, _, _ = draw(policy, tgt, n * oversample, cfg, scorer, accept,
                                 progress=progress)
            for r in results:
                c = canonical_smiles(r.smiles) if r.smiles else None
                if c and c not in seen and c not in keys:
                    keys.add(c)
                    r.smiles = c
                    pool.append(r)
            if len(pool) >= n * min(oversample, 2):
                break
    except (SamplingError, ScoringError, ValueError) as err:
        raise WorkbenchError(str(err)) from None
    finally:
        scorer.close()
    if len(pool) < n:
        note(f"warning: only {len(pool)} new molecules came out of the model; the batch "
             f"has {len(pool)} rather than {n}")
    picked = diverse_subset([r.smiles for r in pool], n, seed)
    chosen = [pool[i] for i in picked]
    rows = compound_rows(policy, chosen, load_training_molecules(wb.model_dir))
    return [{"round": rnd, "rank": i + 1, **row} for i, row in enumerate(rows)]


def batch_rows(table: pd.DataFrame) -> list[dict]:
    """A round's batch as it was written (its rows in rank order)."""
    return [json.loads(s) for s in table.sort_values("rank")["batch_json"]]


def diverse_subset(smiles: list[str], n: int, seed: int) -> list[int]:
    """Indices of ``n`` of ``smiles`` picked for diversity by RDKit's MaxMinPicker on Morgan
    bit vectors (r = 2, 2048 bits), seeded; all of them, in order, when there are at most n.
    Unparseable entries are never picked."""
    from rdkit.Chem import rdFingerprintGenerator
    from rdkit.SimDivFilters.rdSimDivPickers import MaxMinPicker

    valid = [i for i, s in enumerate(smiles) if to_mol(s) is not None]
    if len(valid) <= n:
        return valid
    gen = rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)
    fps = [gen.GetFingerprint(to_mol(smiles[i])) for i in valid]
    picks = MaxMinPicker().LazyBitVectorPick(fps, len(fps), n, seed=seed)
    return [valid[i] for i in picks]


def _plain(x):
    """JSON for numpy scalars (a batch row is stored as JSON text)."""
    return x.item() if hasattr(x, "item") else str(x)
