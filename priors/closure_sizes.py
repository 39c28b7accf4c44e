#!/usr/bin/env python
"""Add ``closure_sizes`` to a dataset's grammar (datasets built before the builder recorded
them): replay every logged episode through the grammar and collect the cycle size of each
one-token ring closure (see dt.mdp.grammar). Prints the sizes with their counts.

    python priors/closure_sizes.py data/moses-prior-traj [--model priors/moses]

With --model, the checkpoint's grammar (config.json metadata) gets the same field.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pyarrow.parquet as pq  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from dt.utils.cli import bar_options  # noqa: E402
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.mdp.grammar import Grammar  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--model", default=None)
    args = ap.parse_args(argv)
    path = Path(args.dataset) / "grammar.json"
    spec = json.loads(path.read_text())
    grammar = Grammar.from_json({k: v for k, v in spec.items() if k != "closure_sizes"})
    counts: Counter = Counter()
    shards = sorted(Path(args.dataset, "data").glob("*.parquet"))
    for shard in tqdm(shards, desc="shards", **bar_options()):
        for actions in pq.read_table(shard, columns=["actions"]).column("actions").to_pylist():
            state = grammar.new_state()
            for a in actions:
                if state.reading_index:
                    size = grammar.closure_size(state, a)
                    if size is not None:
                        counts[size] += 1
                grammar.apply(state, a)
    print(dict(sorted(counts.items())))
    spec["closure_sizes"] = sorted(counts)
    write_text_atomic(path, json.dumps(spec, indent=1))
    if args.model:
        cfg_path = Path(args.model) / "config.json"
        cfg = json.loads(cfg_path.read_text())
        cfg["metadata"]["grammar"]["closure_sizes"] = sorted(counts)
        write_text_atomic(cfg_path, json.dumps(cfg, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
