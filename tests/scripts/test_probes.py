"""Issue 40's probes, as a careless or hostile user tried them: each either works or fails in
one line (``error: ...``, exit 2, no traceback), and nothing the user had is overwritten or
left half-written. Only the probes no other test covers are here; the others are named in
the issue's audit (test ids beside each probe). In-process where the script's ``main`` says
it all (an interpreter costs seconds), a subprocess where the behaviour is the process's
(a kill, a size limit, workers)."""

from __future__ import annotations

import builtins
import errno
import gzip
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT, load_script

sys.path.insert(0, str(ROOT / "tests" / "campaign"))  # campaign_helpers.bare_workbench

ENV = {**os.environ, "HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
TRAIN_TINY = ["--hidden_size", "32", "--n_layer", "1", "--n_head", "2",
              "--per_device_train_batch_size", "16", "--disable_tqdm", "true",
              "--logging_steps", "1", "--init_from", "none", "--report_to", "none"]
LINUX_PROC = pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")


def _corpus(path: Path, n: int, header: str = "smiles") -> Path:
    """The first ``n`` molecules of the embedded corpus as a .smi file (with a header)."""
    with gzip.open(ROOT / "data" / "default_corpus.smi.gz", "rt") as f:
        lines = [next(f).strip() for _ in range(n + 1)][1:]
    path.write_text(header + "\n" + "\n".join(lines) + "\n")
    return path


def _one_line_error(err: str, *parts: str) -> str:
    """The one line of ``err`` (progress bars aside): it starts with 'error:', holds each of
    ``parts``, and there is no traceback."""
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.strip().splitlines() if line.strip() and "%|" not in line]
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    for p in parts:
        assert p in lines[0], lines[0]
    return lines[0]


def _leftovers(directory: Path) -> list[str]:
    """Temporary files or directories a writer left behind (dot-names)."""
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def _build(*args: str) -> int:
    return load_script("data/build_dataset.py").main([*args, "--progress", "false"])


def _generate(*args: str) -> int:
    return load_script("generate.py").main(list(args))


def _train(*args: str) -> int:
    return load_script("train.py").main([*TRAIN_TINY, *args])


def _run(script: str, *args: str, limit_bytes: int | None = None,
         timeout: int = 300) -> subprocess.CompletedProcess:
    """``script`` in a fresh interpreter; ``limit_bytes``: no file it writes may grow past
    that size (RLIMIT_FSIZE: a write beyond it fails as on a full disk, with EFBIG)."""
    def limit():
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True,
                          text=True, cwd=ROOT, env=ENV, timeout=timeout,
                          preexec_fn=limit if limit_bytes else None)


# -- a disk that fills up, in-process: every write into a chosen place fails with ENOSPC ------


class _FullDiskFile:
    """A file opened for writing on a full disk: every write raises OSError(ENOSPC)."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def writelines(self, lines):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()

    def __iter__(self):
        return iter(self._f)


def _fill_disk(monkeypatch, full: callable) -> list[str]:
    """Make ``open``/``io.open`` for writing fail with ENOSPC on the paths ``full(path)``
    accepts; returns the list of paths that were refused so (a test checks it was hit)."""
    real = builtins.open
    hit: list[str] = []

    def fake_open(file, mode="r", *args, **kwargs):
        f = real(file, mode, *args, **kwargs)
        if isinstance(file, (str, os.PathLike)) and any(m in mode for m in "wax+") \
                and full(Path(file)):
            hit.append(str(file))
            return _FullDiskFile(f)
        return f

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    return hit


def _disk_full_line(err: str) -> str:
    line = _one_line_error(err)
    assert any(w in line.lower() for w in ("space", "disk", "full")), line
    return line


# -- resources without bound ----------------------------------------------------------------------


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def test_build_workers_beyond_the_cores_are_capped_with_a_note(tmp_path, capsys):
    corpus = _corpus(tmp_path / "c.smi", 12)
    code = _build("--input", str(corpus), "--out", str(tmp_path / "o"), "--workers", "100000",
                  "--val_fraction", "0")
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"--workers 100000 is more than the {_cores()} CPU cores available" in err, err
    assert (tmp_path / "o" / "build.json").is_file()


def test_generate_workers_beyond_the_cores_are_capped_with_a_note(tiny_model, tmp_path, capsys):
    out = tmp_path / "hits.csv"
    code = _generate("--model", str(tiny_model), "--target", "0.8", "--num", "2",
                     "--max_steps", "5", "--workers", "100000", "--out", str(out))
    err = capsys.readouterr().err
    assert code == 0, err[-2000:]
    assert f"--workers 100000 is more than the {_cores()} CPU cores available" in err, err
    assert len(out.read_text().strip().splitlines()) == 3  # the header and 2 compounds


def test_generate_num_beyond_any_memory_is_refused_before_allocating(tiny_model, tmp_path,
                                                                    capsys):
    out = tmp_path / "hits.csv"
    code = _generate("--model", str(tiny_model), "--target", "0.8", "--num", "10000000000",
                     "--out", str(out))
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--num")
    assert not out.exists()


# -- encodings: what a spreadsheet saves, at the scripts ---------------------------------------


def test_build_reads_a_measured_column_behind_a_byte_order_mark(tmp_path, capsys):
    with gzip.open(ROOT / "data" / "default_corpus.smi.gz", "rt") as f:
        smiles = [next(f).strip() for _ in range(13)][1:]
    rows = "".join(f"{s},{5 + 0.25 * i}\r\n\r\n" for i, s in enumerate(smiles))
    path = tmp_path / "assay.csv"
    path.write_bytes(("\ufeffSmiles,pIC50\r\n" + rows).encode("utf-8"))
    code = _build("--input", str(path), "--objective", "qed,column=pIC50",
                  "--out", str(tmp_path / "o"), "--val_fraction", "0", "--workers", "1")
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "o" / "build.json").read_text())["summary"]
    assert summary["molecules_read"] == 12 and summary["rejected"] == {}


def test_workbench_observe_reads_a_results_file_behind_a_byte_order_mark(tmp_path, capsys):
    from tests.campaign.campaign_helpers import bare_workbench

    w = bare_workbench(tmp_path / "W", "column=pIC50")
    results = tmp_path / "results.csv"
    results.write_bytes("\ufeffSmiles,pIC50\r\nCCO,6.1\r\nCCCC,5.2\r\n\r\n".encode("utf-8"))
    assert load_script("workbench.py").main(["observe", "--dir", str(w.dir), str(results)]) == 0, \
        capsys.readouterr().err
    obs = w.observations()
    assert sorted(obs["canonical"]) == ["CCCC", "CCO"] and sorted(obs["pIC50"]) == [5.2, 6.1]


# -- overwrites ---------------------------------------------------------------------------------


def test_train_refuses_an_output_dir_of_the_users_that_is_no_molDT_run(tiny_dataset, tmp_path,
                                                                      capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text('{"mine": 1}')
    (mine / "notes.txt").write_text("thesis")
    code = _train("--dataset", str(tiny_dataset), "--output_dir", str(mine), "--max_steps", "1",
                  "--calibrate_rollouts", "0")
    assert code == 2
    _one_line_error(capsys.readouterr().err, str(mine), "--overwrite_output_dir")
    assert (mine / "config.json").read_text() == '{"mine": 1}'
    assert sorted(p.name for p in mine.iterdir()) == ["config.json", "notes.txt"]


# -- unwritable places: refused before any work, for every script and output flag ---------------


@pytest.fixture
def readonly_dir(tmp_path):
    """A directory nothing can be created in: chmod 555, or for root (whom permissions do not
    stop) a read-only tmpfs where mounting is allowed."""
    d = tmp_path / "readonly"
    d.mkdir()
    if os.geteuid() != 0:
        d.chmod(0o555)
        yield d
        d.chmod(0o755)
        return
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)],
                       capture_output=True)
    if r.returncode != 0:
        pytest.skip("running as root and cannot mount a read-only tmpfs")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True)


def _place(kind: str, tmp_path: Path, readonly: Path | None) -> Path:
    if kind in ("/proc", "/sys") and not Path(kind).is_dir():
        pytest.skip(f"no {kind}")
    if kind == "/proc":
        return Path("/proc/x")
    if kind == "/sys":
        return Path("/sys/moldt-probe/x")
    if kind == "file-parent":
        (tmp_path / "afile").write_text("mine")
        return tmp_path / "afile" / "x"
    return readonly / "x"


PLACES = ["/proc", "/sys", "file-parent", "read-only"]


@pytest.mark.parametrize("kind", PLACES)
def test_build_to_an_unwritable_place_is_one_line(kind, tmp_path, request, capsys):
    readonly = request.getfixturevalue("readonly_dir") if kind == "read-only" else None
    out = _place(kind, tmp_path, readonly)
    corpus = _corpus(tmp_path / "c.smi", 5)
    assert _build("--input", str(corpus), "--out", str(out)) == 2
    _one_line_error(capsys.readouterr().err, "--out")
    assert not out.exists()
    if kind == "file-parent":
        assert (tmp_path / "afile").read_text() == "mine"


@pytest.mark.parametrize("kind", PLACES)
def test_train_to_an_unwritable_place_is_one_line(kind, tiny_dataset, tmp_path, request, capsys):
    readonly = request.getfixturevalue("readonly_dir") if kind == "read-only" else None
    out = _place(kind, tmp_path, readonly)
    code = _train("--dataset", str(tiny_dataset), "--output_dir", str(out), "--max_steps", "1",
                  "--calibrate_rollouts", "0")
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--output_dir")
    assert not out.exists()
    if kind == "file-parent":
        assert (tmp_path / "afile").read_text() == "mine"


@pytest.mark.parametrize("flag", ["--sdf", "--grid", "--out"])
@pytest.mark.parametrize("kind", PLACES)
def test_generate_to_an_unwritable_place_writes_nothing(kind, flag, tiny_model, tmp_path, request,
                                                        capsys):
    """Every output path is checked before any work: a bad --sdf or --grid used to leave the
    CSV written and the rest lost."""
    readonly = request.getfixturevalue("readonly_dir") if kind == "read-only" else None
    bad = _place(kind, tmp_path, readonly)
    outputs = {"--out": tmp_path / "hits.csv", "--sdf": tmp_path / "hits.sdf",
               "--grid": tmp_path / "hits.png"}
    outputs[flag] = bad.with_suffix({"--out": ".csv", "--sdf": ".sdf", "--grid": ".png"}[flag])
    args = [a for f, p in outputs.items() for a in (f, str(p))]
    code = _generate("--model", str(tiny_model), "--target", "0.8", "--num", "2",
                     "--max_steps", "5", *args)
    err = capsys.readouterr().err
    assert code == 2
    _one_line_error(err, flag)
    assert "rollouts" not in err  # refused before any work
    assert not any(p.exists() for p in outputs.values())
    if kind == "file-parent":
        assert (tmp_path / "afile").read_text() == "mine"


# -- full disks -----------------------------------------------------------------------------------


def test_a_build_that_fills_the_disk_is_one_line_and_keeps_the_old_dataset(tmp_path, monkeypatch,
                                                                          capsys):
    corpus = _corpus(tmp_path / "c.smi", 10)
    out = tmp_path / "o"
    assert _build("--input", str(corpus), "--out", str(out), "--val_fraction", "0",
                  "--workers", "1") == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    hit = _fill_disk(monkeypatch, lambda p: p.is_relative_to(tmp_path) and p != corpus)
    code = _build("--input", str(corpus), "--out", str(out), "--val_fraction", "0",
                  "--workers", "1", "--overwrite", "true")
    monkeypatch.undo()
    assert hit, "the build wrote no file through open(): the simulated full disk was not hit"
    assert code == 2
    _disk_full_line(capsys.readouterr().err)
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # --overwrite replaces the old dataset only with a complete one
    assert _leftovers(tmp_path) == []


def test_generate_on_a_full_disk_is_one_line_and_keeps_the_old_table(tiny_model, tmp_path,
                                                                    monkeypatch, capsys):
    out = tmp_path / "hits.csv"
    out.write_text("smiles\nCCO\n")  # the user's earlier results
    hit = _fill_disk(monkeypatch, lambda p: p.parent == tmp_path)
    code = _generate("--model", str(tiny_model), "--target", "0.8", "--num", "2",
                     "--max_steps", "5", "--out", str(out),
                     "--temperature", "0.7")  # no note that the tiny model is uncalibrated
    monkeypatch.undo()
    assert hit, "generate.py wrote no file through open(): the simulated full disk was not hit"
    assert code == 2
    _disk_full_line(capsys.readouterr().err)
    assert out.read_text() == "smiles\nCCO\n" and _leftovers(tmp_path) == []


@pytest.mark.slow
def test_a_build_that_cannot_write_its_files_is_one_line_in_the_real_script(tmp_path):
    corpus = _corpus(tmp_path / "c.smi", 300)
    out = tmp_path / "o"
    r = _run("data/build_dataset.py", "--input", str(corpus), "--out", str(out),
             "--progress", "false", limit_bytes=3000)
    assert r.returncode == 2
    _one_line_error(r.stderr)
    assert not out.exists() and _leftovers(tmp_path) == []


@pytest.mark.slow
def test_an_sdf_that_cannot_be_written_whole_is_an_error_not_a_truncated_file(tiny_model,
                                                                             tmp_path):
    sdf = tmp_path / "hits.sdf"
    r = _run("generate.py", "--model", str(tiny_model), "--target", "0.8", "--num", "30",
             "--max_steps", "10", "--rerank", "1", "--temperature", "0.7", "--sdf", str(sdf),
             limit_bytes=3000)
    assert r.returncode == 2, (r.returncode, r.stdout[-300:],
                               sdf.exists() and sdf.read_text().count("$$$$"))
    _one_line_error(r.stderr)
    assert not sdf.exists() and _leftovers(tmp_path) == []


# -- damaged side files, at the scripts -----------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncated", "missing"])
def test_generate_with_a_damaged_training_record_is_one_line(damage, tiny_model, tmp_path,
                                                            capsys):
    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    record = model / "training_molecules.safetensors"
    if damage == "missing":
        record.unlink()
    else:
        record.write_bytes(record.read_bytes()[:len(record.read_bytes()) // 2])
    out = tmp_path / "hits.csv"
    code = _generate("--model", str(model), "--target", "0.8", "--num", "2", "--max_steps", "5",
                     "--out", str(out))
    assert code == 2
    _one_line_error(capsys.readouterr().err, "training_molecules.safetensors", "novelty")
    assert not out.exists()


def _halve(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


@pytest.mark.parametrize("damage, message", [
    (lambda c: _halve(c / "model.safetensors"), "model.safetensors is not a readable"),
    (lambda c: (c / "trainer_state.json").unlink(), "it has no trainer_state.json"),
])
def test_resuming_from_a_damaged_checkpoint_through_train_py_is_one_line(
        damage, message, tiny_model, tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_model, run)
    damage(run / "checkpoint-6")
    weights = (run / "model.safetensors").read_bytes()
    code = _train("--dataset", str(tiny_dataset), "--output_dir", str(run),
                  "--resume_from_checkpoint", "last", "--calibrate_rollouts", "0")
    assert code == 2
    _one_line_error(capsys.readouterr().err, f"cannot resume from {run / 'checkpoint-6'}", message,
                    f"--resume_from_checkpoint {run / 'checkpoint-3'} resumes")
    assert (run / "model.safetensors").read_bytes() == weights  # the finished model untouched


# -- an incomplete run, orphans: real processes killed ------------------------------------------


@pytest.mark.slow
def test_a_run_killed_9_while_calibrating_is_refused_by_generate(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *TRAIN_TINY,
                             "--dataset", str(tiny_dataset), "--output_dir", str(run),
                             "--max_steps", "4", "--save_steps", "2", "--eval_steps", "2",
                             "--calibrate_rollouts", "60"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT, env=ENV)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if '"calibration": "started"' in (run / "config.json").read_text():
                    break
            except OSError:
                pass
            time.sleep(0.05)
        assert proc.poll() is None, "train.py ended before its calibration could be killed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    out = tmp_path / "hits.csv"
    code = _generate("--model", str(run), "--target", "0.8", "--num", "2", "--out", str(out))
    assert code == 2
    _one_line_error(capsys.readouterr().err, "stopped while calibrating",
                    "--resume_from_checkpoint last")
    assert not out.exists()


# The workers of a build killed with kill -9 die with it:
# tests/data/test_builder.py::test_a_killed_build_leaves_no_worker_behind.


# -- numbers ------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["1e308", "-1e308", "1e30"])
def test_a_target_beyond_what_the_model_represents_is_one_line(target, tiny_model, tmp_path,
                                                               capsys):
    out = tmp_path / "hits.csv"
    code = _generate("--model", str(tiny_model), f"--target={target}", "--num", "2",
                     "--out", str(out))
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--target")
    assert not out.exists()


def test_a_negative_target_in_exponent_form_is_read_as_a_value(tiny_model, tmp_path, capsys):
    code = _generate("--model", str(tiny_model), "--target", "-1e3", "--num", "2",
                     "--out", str(tmp_path / "hits.csv"))
    assert code == 2
    line = _one_line_error(capsys.readouterr().err, "--target")
    assert "expected one argument" not in line, line


def test_train_refuses_negative_calibrate_rollouts(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "o"
    code = _train("--dataset", str(tiny_dataset), "--output_dir", str(out), "--max_steps", "2",
                  "--calibrate_rollouts", "-1")
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--calibrate_rollouts")
    assert not (out / "model.safetensors").exists()


def test_train_refuses_a_time_budget_of_zero_minutes(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "o"
    code = _train("--dataset", str(tiny_dataset), "--output_dir", str(out), "--max_steps", "2",
                  "--calibrate_rollouts", "0", "--max_minutes", "0")
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--max_minutes")
    assert not (out / "model.safetensors").exists()


# -- values that poison a campaign: at the build --------------------------------------------------


def test_build_refuses_a_measured_value_no_model_can_represent(tmp_path, capsys):
    with gzip.open(ROOT / "data" / "default_corpus.smi.gz", "rt") as f:
        smiles = [next(f).strip() for _ in range(13)][1:]
    values = [f"{5 + 0.25 * i}" for i in range(12)]
    values[4] = "-1e300"
    path = tmp_path / "assay.csv"
    path.write_text("smiles,pIC50\n" + "".join(f"{s},{v}\n" for s, v in zip(smiles, values)))
    out = tmp_path / "o"
    code = _build("--input", str(path), "--objective", "qed,column=pIC50", "--out", str(out),
                  "--val_fraction", "0", "--workers", "1")
    assert code == 2
    _one_line_error(capsys.readouterr().err, "pIC50", "record 5")
    assert not out.exists() and _leftovers(tmp_path) == []
