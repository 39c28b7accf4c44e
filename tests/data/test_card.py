"""dt.data.card: the dataset card (README.md), its YAML header for `datasets` and what it
records of a build, on hand-made build records (exact lines) and on the session's tiny dataset
(the card is its metadata rendered, and names exactly the shards on disk)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import yaml

from dt.data.builder import BuildConfig, BuildSummary
from dt.data.card import dataset_card
from dt.mdp.grammar import Grammar
from dt.mdp.objectives import ObjectiveSet

GRAMMAR = Grammar.from_token_sequences([["[C]", "[C]", "[O]"], ["[C]", "[=C]"]])
SHARDS = {"train": ["train-00000-of-00002-0a1b2c3d.parquet",
                    "train-00001-of-00002-4e5f6a7b.parquet"],
          "validation": ["validation-00000-of-00001-8c9d0e1f.parquet"]}
Q = {"min": 0.1, "p05": 0.15, "p25": 0.3, "p50": 0.5, "p75": 0.6, "p95": 0.8, "max": 0.9,
     "mean": 0.45}


def _cfg(**kw) -> SimpleNamespace:
    """The BuildConfig fields the card reads."""
    return SimpleNamespace(**{"input": "/somewhere/corpus.smi", "seed": 7,
                              "exclude": None, **kw})


def _summary(names=("qed",), **kw) -> SimpleNamespace:
    """A build record: 5 read, 3 accepted (2 train, 1 validation), one trajectory each."""
    return SimpleNamespace(**{
        "molecules_read": 5, "molecules_accepted": 3,
        "trajectories": {"train": 2, "validation": 1},
        "molecules_per_split": {"train": 2, "validation": 1},
        "returns": {n: Q for n in names}, "steps": {"min": 3, "p50": 9, "max": 21},
        "rejected": {"unparseable SMILES": 1, "several fragments": 1},
        "rejected_examples": {"unparseable SMILES": ["C1CC("], "several fragments": ["CCO.Cl"]},
        "proxy": {}, "duplicates": {}, **kw})


def _header(card: str) -> dict:
    assert card.startswith("---\n")
    head, sep, _ = card[4:].partition("\n---\n")
    assert sep, "the YAML header is not closed"
    return yaml.safe_load(head)


def test_the_yaml_header_names_each_splits_exact_shards():
    card = dataset_card(_cfg(), ObjectiveSet.parse("qed"), GRAMMAR, _summary(), SHARDS)
    header = _header(card)
    assert header == {
        "configs": [{"config_name": "default", "data_files": [
            {"split": "train", "path": ["data/" + n for n in SHARDS["train"]]},
            {"split": "validation", "path": ["data/" + n for n in SHARDS["validation"]]}]}],
        "tags": ["chemistry", "decision-transformer", "molDT"]}


def test_an_empty_split_is_left_out_of_the_header_but_counted_in_the_table():
    summary = _summary(trajectories={"train": 3, "validation": 0},
                       molecules_per_split={"train": 3, "validation": 0})
    card = dataset_card(_cfg(), ObjectiveSet.parse("qed"), GRAMMAR, summary,
                        {"train": SHARDS["train"], "validation": []})
    splits = [d["split"] for d in _header(card)["configs"][0]["data_files"]]
    assert splits == ["train"]  # `datasets` cannot read a zero-row shard
    assert "| validation | 0 | 0 |" in card.splitlines()


def test_the_card_records_source_grammar_objectives_splits_returns_and_rejections():
    card = dataset_card(_cfg(exclude="/elsewhere/test_set.smi"),
                        ObjectiveSet.parse("qed,logp"), GRAMMAR, _summary(("qed", "logp")),
                        SHARDS)
    lines = card.splitlines()
    expected = [
        "# molDT trajectory dataset: qed, logp",
        "- corpus: `corpus.smi`",  # the file's name, not the builder's path
        "- molecules read: 5, accepted: 3",
        "- atom orderings: the canonical one per molecule, seed: 7",
        f"- grammar: {GRAMMAR.num_actions} actions (STOP = 0), max length 60 tokens",
        '- objectives: {"objectives": [{"name": "qed"}, {"name": "logp"}]}',
        "- excluded: molecules of `test_set.smi`",
        "| train | 2 | 2 |",
        "| validation | 1 | 1 |",
        "| qed | 0.1 | 0.15 | 0.3 | 0.5 | 0.6 | 0.8 | 0.9 | 0.45 |",
        "| logp | 0.1 | 0.15 | 0.3 | 0.5 | 0.6 | 0.8 | 0.9 | 0.45 |",
        "Episode length (steps incl. STOP): min 3, median 9, max 21.",
        "| unparseable SMILES | 1 | `C1CC(` |",
        "| several fragments | 1 | `CCO.Cl` |",
    ]
    for line in expected:
        assert line in lines, line
    # the sections come in the card's order
    sections = [x for x in lines if x.startswith("## ")]
    assert sections == ["## Source", "## Splits (by molecule: no molecule is in both)",
                        "## Return distribution (final-molecule score, per objective)",
                        "## Rejected molecules", "## Columns"]
    assert card.endswith("(0: canonical, the only one written)\n")  # ends with a newline


def test_a_build_without_rejections_says_none_and_dense_rewards_say_nothing_more():
    card = dataset_card(_cfg(), ObjectiveSet.parse("logp"), GRAMMAR,
                        _summary(("logp",), rejected={}, rejected_examples={}), SHARDS)
    lines = card.splitlines()
    assert lines[lines.index("## Rejected molecules") + 2] == "None."
    assert "- excluded: none" in lines
    assert "final molecule (f of the empty molecule is 0)." in lines  # no measured, no terminal
    assert "terminal" not in card


def test_a_return_free_card_says_so_and_has_no_returns():
    card = dataset_card(_cfg(), ObjectiveSet.parse("none"), GRAMMAR, _summary(()), SHARDS)
    lines = card.splitlines()
    assert "# molDT trajectory dataset: return-free (a prior)" in lines
    assert ('- objectives: {"objectives": []} (none: states and actions only, no '
            "`rewards`/`returns` columns)") in lines
    table = lines.index("| objective | min | p05 | p25 | p50 | p75 | p95 | max | mean |")
    assert lines[table + 2] == ""  # a header and no row


def test_terminal_rewards_are_explained_only_for_the_objectives_that_have_them():
    both = dataset_card(_cfg(), ObjectiveSet.parse("qed,logp", rewards="terminal"), GRAMMAR,
                        _summary(("qed", "logp")), SHARDS)
    assert ("Built with terminal rewards (`--rewards`): every computed objective's reward is "
            "its final score, on the STOP step") in both
    one = dataset_card(_cfg(), ObjectiveSet.parse("qed,logp", rewards=["dense", "terminal"]),
                       GRAMMAR, _summary(("qed", "logp")), SHARDS)
    assert "the reward of logp is its final score" in one and "every computed" not in one


@pytest.mark.parametrize("proxy, intro, column", [
    ({}, "; a measured objective's reward is terminal (below).",
     "objective's is 0 but on the STOP step)"),
    ({"objectives": ["pIC50"]}, "; a measured objective's rewards come from a learned proxy "
     "(below).", "objective's is the proxy's change, and value - p(s_T) on STOP)"),
])
def test_a_measured_objective_changes_the_intro_and_the_rewards_column(proxy, intro, column):
    card = dataset_card(_cfg(input="/x/assay.csv"), ObjectiveSet.parse("qed,column=pIC50"),
                        GRAMMAR, _summary(("qed", "pIC50"), proxy=proxy,
                                          duplicates={"rows": 0, "molecules": 0,
                                                      "differing": 0}), SHARDS)
    assert intro in card
    rewards = next(x for x in card.splitlines() if x.startswith("- `rewards`"))
    assert rewards.endswith(column)
    assert "## Measured objectives (read from the input, not computed)" in card


def test_the_card_of_a_built_dataset_is_its_recorded_metadata_rendered(tiny_dataset):
    """README.md holds nothing its JSON files do not: re-rendered from build.json,
    objectives.json and grammar.json and the shards on disk, it is the same text."""
    build = json.loads((tiny_dataset / "build.json").read_text())
    shards = {s: sorted(p.name for p in (tiny_dataset / "data").glob(f"{s}-*.parquet"))
              for s in ("train", "validation")}
    card = (tiny_dataset / "README.md").read_text()
    again = dataset_card(BuildConfig(**build["config"]),
                         ObjectiveSet.from_json(json.loads(
                             (tiny_dataset / "objectives.json").read_text())),
                         Grammar.load(tiny_dataset / "grammar.json"),
                         BuildSummary(**build["summary"]), shards)
    assert card == again
    listed = {d["split"]: d["path"] for d in _header(card)["configs"][0]["data_files"]}
    assert listed == {s: [f"data/{n}" for n in names] for s, names in shards.items()}
    assert all((tiny_dataset / p).is_file() for paths in listed.values() for p in paths)
