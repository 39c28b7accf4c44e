"""The dataset card: the README.md of a built dataset directory (a YAML header naming the
splits for ``datasets``, then what was built: source, splits, returns, rejections, columns)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dt.data.dataset import SPLITS
from dt.mdp.grammar import Grammar
from dt.data.measured import measured_card
from dt.mdp.objectives import ObjectiveSet


def _terminal_sentence(objectives: ObjectiveSet) -> str:
    """The card's sentence on the computed objectives with terminal rewards ("" if none)."""
    computed = ~objectives.measured()
    terminal = [n for n, f, c in zip(objectives.names, objectives.forms, computed)
                if f == "terminal" and c]
    if not terminal:
        return ""
    which = ("every computed objective's reward is" if len(terminal) == computed.sum()
             else f"the reward of {', '.join(terminal)} is")
    return (f" Built with terminal rewards (`--rewards`): {which} its final score, on the STOP "
            "step, so its return-to-go is the final value on every step and its state feature "
            "is 0.")


def dataset_card(cfg: Any, objectives: ObjectiveSet, grammar: Grammar, summary: Any,
                 shards: dict[str, list[str]]) -> str:
    """The dataset card (README.md) of a build with config ``cfg`` (a ``BuildConfig``) and
    ``summary`` (its ``BuildSummary``): YAML header for `datasets`, then what was built."""
    lines = ["---", "configs:", "- config_name: default", "  data_files:"]
    for s in SPLITS:  # `datasets` cannot read a zero-row shard: an empty split is left out
        if summary.trajectories.get(s, 0):
            # Exact file names, not a glob: `datasets` keys its cache on this configuration,
            # so a dataset rebuilt in place (new content digests) is never read stale.
            lines += [f"  - split: {s}", "    path:"]
            lines += [f"    - data/{name}" for name in shards.get(s, [])]
    lines += [
        "tags:",
        "- chemistry",
        "- decision-transformer",
        "- molDT",
        "---",
        "",
        f"# molDT trajectory dataset: {', '.join(objectives.names) or 'return-free (a prior)'}",
        "",
        "Logged molecular-edit trajectories built by `data/build_dataset.py` (molDT). Each row",
        "is one episode that builds a molecule one SELFIES token at a time; the reward of a",
        "step is the change of the objective, so the rewards of a row sum to the score of its",
        "final molecule (f of the empty molecule is 0)"
        + (("; a measured objective's rewards come from a learned proxy (below)."
            if getattr(summary, "proxy", None) else
            "; a measured objective's reward is terminal (below).")
           if objectives.measured().any() else ".")
        + _terminal_sentence(objectives),
        "",
        "## Source",
        "",
        f"- corpus: `{Path(cfg.input).name}`",
        f"- molecules read: {summary.molecules_read}, accepted: {summary.molecules_accepted}",
        f"- atom orderings: the canonical one per molecule, seed: {cfg.seed}",
        f"- grammar: {grammar.num_actions} actions (STOP = 0), max length {grammar.max_length}"
        " tokens",
        f"- objectives: {json.dumps(objectives.to_json())}"
        + (" (none: states and actions only, no `rewards`/`returns` columns)" if not len(objectives)
           else ""),
        f"- excluded: molecules of `{Path(cfg.exclude).name}`" if cfg.exclude else "- excluded: none",
        "",
        "## Splits (by molecule: no molecule is in both)",
        "",
        "| split | molecules | trajectories |",
        "|---|---|---|",
    ]
    for s in SPLITS:
        lines.append(f"| {s} | {summary.molecules_per_split.get(s, 0)} | "
                     f"{summary.trajectories.get(s, 0)} |")
    lines += ["", "## Return distribution (final-molecule score, per objective)", "",
              "| objective | min | p05 | p25 | p50 | p75 | p95 | max | mean |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, q in summary.returns.items():
        lines.append(f"| {name} | " + " | ".join(str(q[k]) for k in
                     ("min", "p05", "p25", "p50", "p75", "p95", "max", "mean")) + " |")
    lines += measured_card(cfg, objectives, summary)
    s = summary.steps
    lines += ["", f"Episode length (steps incl. STOP): min {s.get('min')}, median {s.get('p50')},"
              f" max {s.get('max')}.", "", "## Rejected molecules", ""]
    if summary.rejected:
        lines += ["| reason | count | examples |", "|---|---|---|"]
        for reason, n in summary.rejected.items():
            ex = ", ".join(f"`{e}`" for e in summary.rejected_examples.get(reason, []))
            lines.append(f"| {reason} | {n} | {ex} |")
    else:
        lines.append("None.")
    lines += ["", "## Columns", "",
              "- `smiles`: canonical SMILES of the final molecule (RDKit, no stereochemistry)",
              "- `actions`: grammar action ids, ending with STOP (0); see `grammar.json`",
              "- `rewards`: per-step reward (a list of K values per step when K > 1; a measured"
              + (" objective's is the proxy's change, and value - p(s_T) on STOP)"
                 if getattr(summary, "proxy", None) else
                 " objective's is 0 but on the STOP step)"),
              "- `states`: per-step state feature vectors; see `features.json`",
              "- `returns`: objective values of the final molecule",
              "- `length`, `ordering`: steps, and the atom ordering (0: canonical, the only one "
              "written)", ""]
    return "\n".join(lines)
