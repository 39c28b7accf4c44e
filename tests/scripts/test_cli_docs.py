"""scripts/cli_docs.py: docs/cli.md is what the scripts' parsers say, and a stale or edited
file is caught."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys

import pytest

from tests.conftest import ROOT


def _load_cli_docs():
    name = "_moldt_script_cli_docs"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / "cli_docs.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up while being built
        spec.loader.exec_module(module)
    return sys.modules[name]


cli_docs = _load_cli_docs()

FAKE = "# Command-line reference\n\n## `train.py`\n\n| `--max_steps` | int | `1200` | Steps. |\n"


@pytest.fixture(scope="module")
def rendered() -> str:
    """What scripts/cli_docs.py would write now (each script asked in a fresh interpreter)."""
    return cli_docs.render()


@pytest.mark.slow
def test_docs_cli_md_is_current(rendered):
    ours = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert ours == rendered, ("docs/cli.md is stale: python scripts/cli_docs.py rewrites it; "
                              + str(cli_docs.stale_line(ROOT / "docs" / "cli.md", rendered)))


@pytest.mark.slow
def test_every_flag_of_every_script_is_in_the_reference(rendered):
    from dt.data.settings import BuildConfig
    from dt.generate.config import GenerationConfig
    from dt.train.settings import ModelArguments, TrainingDefaults

    for script in cli_docs.SCRIPTS:
        assert f"\n## `{script}`\n" in rendered, script
    for cls in (BuildConfig, GenerationConfig, ModelArguments, TrainingDefaults):
        for f in dataclasses.fields(cls):
            assert f"`--{f.name}`" in rendered, (cls.__name__, f.name)
    for command in ("init", "suggest", "observe", "retract", "update", "status"):
        assert f"### `workbench.py {command}`: " in rendered, command
    for method in ("reinforce", "a2c", "ppo", "reinvent", "dt-online"):
        assert f"### `online.py --method {method}`" in rendered, method
    assert "| flag | type | default | meaning |" in rendered
    assert str(ROOT) not in rendered  # no default names this checkout's own path


@pytest.mark.parametrize("change", ["edit", "drop a line", "add a line", "missing"])
def test_check_catches_a_file_that_differs(change, tmp_path, monkeypatch, capsys):
    """--check: exit 1 and one line for a file that is not what would be written, 0 for one
    that is; the comparison is exact (the text is a stand-in for the rendered reference)."""
    monkeypatch.setattr(cli_docs, "render", lambda: FAKE)
    docs = tmp_path / "cli.md"
    docs.write_text(FAKE, encoding="utf-8")
    assert cli_docs.main(["--check", "--out", str(docs)]) == 0
    assert capsys.readouterr().err == ""
    if change == "edit":
        docs.write_text(FAKE.replace("`1200`", "`1000`"), encoding="utf-8")
    elif change == "drop a line":
        docs.write_text(FAKE.rsplit("\n", 2)[0] + "\n", encoding="utf-8")
    elif change == "add a line":
        docs.write_text(FAKE + "| `--seed` | int | `42` | Seed. |\n", encoding="utf-8")
    else:
        docs.unlink()
    before = docs.read_text(encoding="utf-8") if docs.exists() else None
    assert cli_docs.main(["--check", "--out", str(docs)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "python scripts/cli_docs.py" in err[0], err
    assert ("missing" if change == "missing" else "stale") in err[0]
    if change == "edit":
        assert "at line 5" in err[0]
    assert (docs.read_text(encoding="utf-8") if docs.exists() else None) == before  # untouched


def test_writing_replaces_the_file_with_the_reference(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli_docs, "render", lambda: FAKE)
    docs = tmp_path / "docs" / "cli.md"
    docs.parent.mkdir()
    docs.write_text("old\n", encoding="utf-8")
    assert cli_docs.main(["--out", str(docs)]) == 0
    assert docs.read_text(encoding="utf-8") == FAKE
    assert [p.name for p in docs.parent.iterdir()] == ["cli.md"]  # no temporary file left
    assert cli_docs.main(["--check", "--out", str(docs)]) == 0
    assert "wrote" in capsys.readouterr().out


def test_a_script_that_fails_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    def broken():
        raise cli_docs.DocsError("train.py --help_markdown failed: boom")

    monkeypatch.setattr(cli_docs, "render", broken)
    assert cli_docs.main(["--check", "--out", str(tmp_path / "x.md")]) == 2
    assert capsys.readouterr().err == "error: train.py --help_markdown failed: boom\n"
