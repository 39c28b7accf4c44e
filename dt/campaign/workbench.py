"""The suggest/observe workbench: a design campaign in rounds around a measured objective.

A workbench is a directory W that holds everything of one campaign::

    W/workbench.json          settings (objective, seed, training budget), history of commands
    W/objective.json          the objective spec (``dt.mdp.objectives``), what every build reads
    W/observations.parquet    every measured compound: smiles, canonical, one column per
                              measured objective, round, suggested_round, suggested, repeat,
                              source, batch (hash of the file it came from), observed_at
    W/suggestions.parquet     every suggested compound: round, rank, smiles, canonical,
                              target_<objective>, seed, n, filters, qed, sa, novel
    W/model/                  the current model (a molDT checkpoint, safetensors), with
                              workbench_model.json (its version and what it was trained on)
    W/progress.png            written by ``status``
    W/.lock                   the lock (its text: the pid and command holding it)

A round is one ``suggest``: round 0 holds the initial logs, round r the r-th batch and the
results observed after it. The round of a compound is derived from the tables, never from a
counter, so a command killed between two writes cannot leave a round half-counted.

Commands (:class:`Workbench`; ``workbench.py`` is the command line over it):

* ``create`` (init): from a trained molDT model (copied into W), from a molDT dataset
  (trained on), or from logged results (a CSV with a SMILES column and the measured columns)
  with an objective such as ``column=pIC50``: the logs are observations of round 0 and a
  first model is trained on them as ``update`` does. The objective must have at least one
  measured objective (a column); computed ones (``qed,column=pIC50``) may sit beside it.
* ``suggest``: samples ``oversample`` x n rollouts from the current model at the target
  (default: the best value observed so far, per objective in its direction), drops every
  molecule already suggested or observed (canonical SMILES), and picks n diverse ones
  (RDKit's MaxMinPicker on Morgan fingerprints, r = 2, 2048 bits, seeded). The batch CSV has
  generate.py's columns plus ``round`` and ``rank``. The seed of a round is derived from the
  workbench seed and the round, so the same seed and state give the same batch. A rerun of the
  same request before anything was observed rewrites the same batch instead of starting a
  new round (a lost batch file can be recovered).
* ``observe``: a results CSV (or SDF) with a SMILES column (any case, as ``dt.data.corpus``
  reads them) and every measured column of the objective; other columns are ignored. Rows
  whose SMILES was never suggested, or was observed before, are accepted and flagged; rows
  with an invalid SMILES or no value are skipped and counted. A missing column, a column
  with no number in it, or a file without a SMILES column is a one-line WorkbenchError. The
  same file content observed twice is recognised (by its hash) and adds nothing.
* ``update``: rebuilds a dataset from all observations (``dt.data.builder.build_dataset``
  with the workbench's objective) and fine-tunes on it (``dt.train.trainer.train``, from the
  shipped prior by default, as ``train.py --init_from``), warm-started from the current
  model's weights whenever they fit (same grammar, features and shapes), with a small
  budget (``steps``, capped at ``minutes`` of wall time). With ``proxy`` set at creation and
  a molDT whose BuildConfig has a ``proxy`` field, the build also fits the learned proxy.
* ``status``: rounds, observations, the best compound per objective, best and top-10 mean
  per round, and progress.png. It takes no lock (it only reads, and writes its PNG
  atomically), so it works while another command runs.

Durability: every file is written to a temporary name in W and renamed into place
(``dt.utils.files``); a new model is built in a temporary directory in W and swapped in with two
renames. ``kill -9`` at any point loses at most the command in flight: the next command (under
the lock) restores a model caught between the two renames and removes the leftovers (W's
dot-entries other than the lock: nothing else can be running then). Every command can be
rerun.

Concurrency: every command but ``status`` holds ``fcntl.flock`` on W/.lock (non-blocking);
a second one fails at once with "W is in use by another workbench command (pid N: update)".
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import fcntl
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from dt.chem.molecules import canonical_smiles, to_mol
from dt.data.corpus import BuildError, parse_value, read_records
from dt.utils.files import unwritable_reason, write_atomic, write_text_atomic
from dt.mdp.objectives import ObjectiveError, ObjectiveSet

FORMAT = "moldt-workbench"
VERSION = 1
STATE_FILE = "workbench.json"
OBJECTIVE_FILE = "objective.json"
OBSERVATIONS = "observations.parquet"
SUGGESTIONS = "suggestions.parquet"
MODEL_DIR = "model"
MODEL_STAMP = "workbench_model.json"
LOCK_FILE = ".lock"
PROGRESS_PNG = "progress.png"
# Columns of the observation table that a measured column may not be named.
RESERVED = ("smiles", "canonical", "round", "suggested_round", "suggested", "repeat", "source",
            "batch", "observed_at")
TOP_K = 10


class WorkbenchError(ValueError):
    """A user-facing, one-line error: bad input, or a workbench that cannot do what was asked."""


class WorkbenchBusy(WorkbenchError):
    """Another workbench command holds the lock of the same directory."""


def _arg(default, help: str):
    """A dataclass field with --help text (workbench.py makes a flag of each)."""
    return field(default=default, metadata={"help": help})


@dataclass
class UpdateSettings:
    """How ``update`` (and the first training at creation) builds and trains: recorded in
    workbench.json at creation; ``steps`` and ``minutes`` may be overridden per update."""

    steps: int = _arg(300, "Optimiser steps per update (with the default model about 1-2 "
                      "minutes on two busy CPU cores).")
    minutes: float = _arg(3.0, "Wall-time cap of one update's training, in minutes.")
    batch_size: int = _arg(32, "Training batch size.")
    learning_rate: float = _arg(3e-4, "Peak AdamW learning rate of a fine-tuning update.")
    init_from: str = _arg("auto", "What a model starts from, as train.py --init_from: 'auto' "
                          "(the shipped prior priors/moses when the molecules fit it), 'none' "
                          "(from scratch, with --hidden_size/--n_layer/--n_head) or a prior's "
                          "path. The current model's weights are loaded over it when they fit.")
    hidden_size: int = _arg(128, "Model width when training from scratch.")
    n_layer: int = _arg(4, "Blocks when training from scratch.")
    n_head: int = _arg(4, "Attention heads when training from scratch.")
    return_dropout: float = _arg(0.1, "As train.py --return_dropout.")
    augment: int = _arg(1, "Atom orderings per observed molecule in the rebuilt dataset "
                        "(the canonical one plus seeded random ones). A molecule any of whose "
                        "orderings needs a SELFIES token the prior lacks is left out of "
                        "training (and said so), so the model keeps its prior.")
    val_fraction: float = _arg(0.1, "Share of molecules held out (validation loss only).")
    workers: int = _arg(min(2, os.cpu_count() or 1), "Dataset-building processes.")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _note(msg: str) -> None:
    print(msg, file=sys.stderr)


def _round_seed(seed: int, rnd: int) -> int:
    """One sampling seed per (workbench seed, round): rounds differ, reruns agree."""
    return (seed * 1_000_003 + rnd * 7919) % (2**31 - 1)


def _top_mean(values: np.ndarray, sign: float, k: int = TOP_K) -> float:
    """Mean of the k best finite values (in the direction ``sign``); NaN if none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return math.nan
    return float(np.mean(np.sort(v * sign)[::-1][:k] * sign))


def _best(values: np.ndarray, sign: float) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.max(v * sign) * sign) if len(v) else math.nan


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


class Workbench:
    """One workbench directory (see the module docstring). Open an existing one with
    ``Workbench(W)``; make a new one with :meth:`create`. Every method raises WorkbenchError
    (one line) for bad input and WorkbenchBusy when another command holds W's lock."""

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)

    # -- files ------------------------------------------------------------------------------

    @property
    def model_dir(self) -> Path:
        return self.dir / MODEL_DIR

    def exists(self) -> bool:
        return (self.dir / STATE_FILE).is_file()

    def state(self) -> dict:
        """workbench.json; WorkbenchError if W is no workbench."""
        path = self.dir / STATE_FILE
        if not path.is_file():
            raise WorkbenchError(f"{self.dir} is not a workbench (no {STATE_FILE}: run "
                                 "workbench.py init first)")
        try:
            state = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise WorkbenchError(f"cannot read {path}: {err}") from None
        if state.get("format") != FORMAT:
            raise WorkbenchError(f"{path} is not a molDT workbench's state file")
        return state

    def _write_state(self, state: dict) -> None:
        write_text_atomic(self.dir / STATE_FILE, json.dumps(state, indent=2) + "\n")

    def _record(self, state: dict, entry: dict) -> None:
        state.setdefault("history", []).append({"time": _now(), **entry})
        self._write_state(state)

    def objectives(self) -> ObjectiveSet:
        """The workbench's objectives (W/objective.json); WorkbenchError if W has none."""
        path = self.dir / OBJECTIVE_FILE
        try:
            return ObjectiveSet.from_json(json.loads(path.read_text()))
        except (OSError, ValueError) as err:
            raise WorkbenchError(f"{self.dir} is not a workbench (cannot read {path}: "
                                 f"{err})") from None

    def measured_columns(self) -> list[str]:
        return [m.column for m in self.objectives().measured_objectives]

    def _table(self, name: str) -> pd.DataFrame | None:
        path = self.dir / name
        return pd.read_parquet(path) if path.is_file() else None

    def observations(self) -> pd.DataFrame:
        """Every observation so far (an empty table before the first)."""
        df = self._table(OBSERVATIONS)
        if df is None:
            cols = {c: pd.Series(dtype="float64") for c in self.measured_columns()}
            df = pd.DataFrame({"smiles": pd.Series(dtype=str), "canonical": pd.Series(dtype=str),
                               **cols, "round": pd.Series(dtype="int64")})
        return df

    def suggestions(self) -> pd.DataFrame:
        """Every suggestion so far (an empty table before the first)."""
        df = self._table(SUGGESTIONS)
        if df is None:
            df = pd.DataFrame({"round": pd.Series(dtype="int64"), "canonical": pd.Series(dtype=str)})
        return df

    def _write_table(self, name: str, df: pd.DataFrame) -> None:
        write_atomic(self.dir / name, lambda tmp: df.to_parquet(tmp, index=False))

    def last_round(self) -> int:
        """The latest round: 0 before the first suggestion."""
        sug = self.suggestions()
        return int(sug["round"].max()) if len(sug) else 0

    def model_stamp(self) -> dict | None:
        path = self.model_dir / MODEL_STAMP
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    # -- lock and recovery ------------------------------------------------------------------

    @contextmanager
    def lock(self, command: str) -> Iterator[None]:
        """Hold W's lock for ``command`` (non-blocking), after recovering what a killed
        command left; WorkbenchBusy at once when another command holds it."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "pid unknown"
            os.close(fd)
            raise WorkbenchBusy(f"{self.dir} is in use by another workbench command "
                                f"({holder})") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}: {command}\n".encode(), 0)
            self._recover()
            yield
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def _recover(self) -> None:
        """Under the lock: put back a model caught between the two renames of a swap, then
        remove every leftover of a killed command (only names the workbench makes: a user's
        .git or .ipynb_checkpoints in W is left alone)."""
        olds = sorted(self.dir.glob(f".{MODEL_DIR}.old-*"), key=lambda p: p.stat().st_mtime)
        if not self.model_dir.exists() and olds:
            olds[-1].rename(self.model_dir)
            _note(f"note: restored {self.model_dir} (an update was killed while swapping models)")
        for path in sorted(self.dir.iterdir()):
            if _own_leftover(path):
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
                _note(f"note: removed {path}, left by an interrupted workbench command")

    # -- init -------------------------------------------------------------------------------

    @classmethod
    def create(cls, directory: str | os.PathLike, *, model: str | None = None,
               dataset: str | None = None, logs: str | None = None,
               objective: str | None = None, seed: int = 0, proxy: bool = False,
               settings: UpdateSettings | None = None, progress: bool = True) -> Workbench:
        """A new workbench in ``directory`` (created; it must not be a workbench already).

        Exactly one source of the first model: ``model`` (a trained molDT checkpoint, copied
        in; ``logs`` may add round-0 observations), ``dataset`` (a molDT dataset with a
        measured objective: trained on, its molecules and values become round 0) or ``logs``
        with ``objective`` (observations of round 0, then trained on as :meth:`update`).
        Raises WorkbenchError for a missing or unusable source, an objective without a
        measured column, ``proxy`` where this molDT has no learned proxies.
        """
        wb = cls(directory)
        if wb.exists():
            raise WorkbenchError(f"{wb.dir} is already a workbench (use another --dir)")
        if wb.dir.exists() and not wb.dir.is_dir():
            raise WorkbenchError(f"{wb.dir} exists and is not a directory")
        if wb.dir.is_dir() and any(not _init_leftover(p) for p in wb.dir.iterdir()):
            raise WorkbenchError(f"{wb.dir} exists and is not empty: a workbench needs a "
                                 "directory of its own")
        if sum(x is not None for x in (model, dataset)) > 1 or (model is None and dataset is None
                                                                 and logs is None):
            raise WorkbenchError("init needs one of --model M, --dataset D or --logs CSV "
                                 "--objective column=NAME")
        if proxy and not _build_has_proxy():
            raise WorkbenchError("--proxy needs learned proxies (a BuildConfig with a proxy "
                                 "field), which this molDT lacks")
        settings = settings or UpdateSettings()
        _check_settings(settings)
        objectives = wb._init_objectives(model, dataset, logs, objective)
        bad = [m.column for m in objectives.measured_objectives if m.column in RESERVED]
        if bad:
            raise WorkbenchError(f"measured column {bad[0]!r} clashes with a column of the "
                                 f"observation table ({', '.join(RESERVED)}): rename it")
        with wb.lock("init"):
            if wb.exists():
                raise WorkbenchError(f"{wb.dir} is already a workbench")
            for p in wb.dir.iterdir():  # an init killed before it finished: start again
                if p.name != LOCK_FILE and _init_leftover(p):
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
                    _note(f"note: removed {p}, left by an interrupted init")
            write_text_atomic(wb.dir / OBJECTIVE_FILE,
                              json.dumps(objectives.to_json(), indent=2) + "\n")
            state = {"format": FORMAT, "version": VERSION, "created": _now(),
                     "objective": objectives.to_json(), "seed": seed, "proxy": proxy,
                     "settings": dataclasses.asdict(settings),
                     "source": {"model": model, "dataset": dataset, "logs": logs},
                     "history": []}
            if dataset is not None:
                wb._import_dataset(dataset, objectives)
            if logs is not None:
                wb._import_file(logs, 0, source="logs", objectives=objectives)
            if model is not None:
                tmp = Path(tempfile.mkdtemp(prefix=".model.new-", dir=wb.dir))
                shutil.copytree(model, tmp / MODEL_DIR, ignore=shutil.ignore_patterns(
                    "checkpoint-*", "runs"))
                write_text_atomic(tmp / MODEL_DIR / MODEL_STAMP, json.dumps(
                    {"version": 0, "source": str(model), "observations": 0,
                     "trained_at": _now()}, indent=2))
                (tmp / MODEL_DIR).rename(wb.model_dir)
                shutil.rmtree(tmp, ignore_errors=True)
            else:  # a first model from the dataset or the logs
                wb._train(state, settings, dataset=dataset, progress=progress)
            # the state file last: until it exists, W is an unfinished init (rerun it)
            wb._record(state, {"command": "init", "observations": len(wb.observations())})
        return wb

    def _init_objectives(self, model: str | None, dataset: str | None, logs: str | None,
                         objective: str | None) -> ObjectiveSet:
        if model is not None or dataset is not None:
            if objective is not None:
                raise WorkbenchError("--objective goes with --logs: a model or dataset brings "
                                     "its own")
            source = Path(model if model is not None else dataset)
            meta = source / ("config.json" if model is not None else "objectives.json")
            if not meta.is_file():
                raise WorkbenchError(f"{source} is not a molDT {'model' if model else 'dataset'}"
                                     f" (no {meta.name})")
            try:
                data = json.loads(meta.read_text())
                objectives = ObjectiveSet.from_json(data["metadata"]["objectives"]
                                                    if model is not None else data)
            except (ValueError, KeyError, TypeError) as err:
                raise WorkbenchError(f"cannot read the objectives of {source}: {err}") from None
            if model is not None:
                from dt.generate.policy import Policy, SamplingError

                try:
                    Policy.load(model)
                except SamplingError as err:
                    raise WorkbenchError(str(err)) from None
        else:
            if objective is None:
                raise WorkbenchError("--logs needs --objective, e.g. --objective column=pIC50")
            try:
                objectives = ObjectiveSet.parse(objective)
            except ObjectiveError as err:
                raise WorkbenchError(str(err)) from None
        if not objectives.measured_objectives:
            raise WorkbenchError(f"the objective ({', '.join(objectives.names) or 'none'}) has "
                                 "no measured column: a workbench optimises measured values "
                                 "(column=NAME)")
        return objectives

    def _import_dataset(self, dataset: str, objectives: ObjectiveSet) -> None:
        """Round 0 from a molDT dataset: each molecule once, with its measured values (its
        return, which for a measured objective is its value)."""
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
        self._append_observations(rows, 0, source=f"dataset {dataset}", batch="dataset")

    # -- observe ----------------------------------------------------------------------------

    def observe(self, path: str | os.PathLike) -> ObserveReport:
        """Add the measured results of ``path`` (see the module docstring) to the current
        round; returns what was accepted, flagged and skipped."""
        with self.lock("observe"):
            state = self.state()
            report = self._import_file(path, self.last_round(), source=Path(path).name,
                                       objectives=self.objectives())
            if not report.already_observed:
                self._record(state, {"command": "observe", "file": str(path),
                                     "round": report.round, "accepted": report.accepted})
            return report

    def _import_file(self, path: str | os.PathLike, rnd: int, source: str,
                     objectives: ObjectiveSet) -> ObserveReport:
        path = Path(path)
        columns = [m.column for m in objectives.measured_objectives]
        report = ObserveReport(file=str(path), round=rnd)
        header = _csv_columns(path) if path.is_file() else None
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
            digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        except BuildError as err:
            raise WorkbenchError(str(err)) from None
        except OSError as err:
            raise WorkbenchError(f"cannot read {path}: {err}") from None
        obs = self._table(OBSERVATIONS)
        if obs is not None and "batch" in obs and (obs["batch"] == digest).any():
            report.already_observed = True
            report.round = int(obs.loc[obs["batch"] == digest, "round"].iloc[0])
            return report
        skipped: Counter = Counter()
        numbers = np.zeros(len(columns), dtype=int)
        texts: list[str | None] = [None] * len(columns)
        rows = []
        for smi, cells in records:
            report.rows += 1
            values, text = [], []  # text: the columns whose cell is not a number
            for j, cell in enumerate(cells):
                try:
                    v = parse_value(cell)
                except ValueError:
                    texts[j] = texts[j] or cell
                    text.append(columns[j])
                    v = math.nan
                numbers[j] += math.isfinite(v)
                values.append(v)
            canonical = canonical_smiles(smi) if smi else None
            if canonical is None:
                skipped["invalid SMILES" if smi else "no SMILES"] += 1
            elif not any(math.isfinite(v) for v in values):
                skipped[f"{text[0]} not a number" if text else "no value"] += 1
            else:
                if text:  # several measured columns: the others' values are kept
                    skipped[f"{text[0]} not a number (row kept)"] += 1
                rows.append({"smiles": smi, "canonical": canonical,
                             **dict(zip(columns, values))})
        for j, c in enumerate(columns):
            if numbers[j] == 0 and texts[j] is not None:
                raise WorkbenchError(f"{path.name}: column {c!r} holds no number (e.g. "
                                     f"{texts[j]!r}): it must be numeric")
        if not rows:
            raise WorkbenchError(f"{path.name}: no row with a valid SMILES and a value of "
                                 f"{', '.join(columns)} ({report.rows} rows read)")
        flags = self._append_observations(rows, rnd, source=source, batch=digest)
        report.accepted = len(rows)
        report.suggested = int(flags["suggested"].sum())
        report.unsuggested = report.accepted - report.suggested
        report.repeats = int(flags["repeat"].sum())
        report.skipped = dict(skipped)
        return report

    def _append_observations(self, rows: list[dict], rnd: int, source: str, batch: str
                             ) -> pd.DataFrame:
        """Append rows (smiles, canonical, measured values) to the observation table with
        their flags; returns the new rows."""
        sug = self.suggestions()
        first_round = (sug.groupby("canonical")["round"].min().to_dict() if len(sug) else {})
        obs = self._table(OBSERVATIONS)
        seen = set(obs["canonical"]) if obs is not None else set()
        new = pd.DataFrame(rows)
        new["round"] = np.int64(rnd)
        new["suggested_round"] = [int(first_round.get(c, -1)) for c in new["canonical"]]
        new["suggested"] = new["suggested_round"] >= 0
        new["repeat"] = [c in seen for c in new["canonical"]]
        new["source"] = source
        new["batch"] = batch
        new["observed_at"] = _now()
        self._write_table(OBSERVATIONS, new if obs is None else pd.concat([obs, new],
                                                                          ignore_index=True))
        return new

    # -- suggest ----------------------------------------------------------------------------

    def suggest(self, n: int = 96, target: str | None = None, out: str | None = None,
                oversample: int = 4, filters: str | None = None, progress: bool = True
                ) -> list[dict]:
        """A batch of ``n`` diverse candidates never suggested or observed before, at
        ``target`` (as generate.py --target; default: the best observed value per
        objective); written to ``out`` (CSV) when given and recorded as a new round.
        Returns the batch's rows."""
        if n < 1 or oversample < 1:
            raise WorkbenchError("--n and --oversample must be at least 1")
        if out:
            reason = unwritable_reason(out)
            if reason:
                raise WorkbenchError(f"cannot write --out {out}: {reason}")
        with self.lock("suggest"):
            state = self.state()
            from dt.generate.policy import Policy, SamplingError, parse_target

            try:
                policy = Policy.load(self.model_dir)
                tgt = (self._default_target(policy) if target is None
                       else parse_target(target, policy.names))
            except SamplingError as err:
                raise WorkbenchError(str(err)) from None
            sug = self.suggestions()
            last = self.last_round()
            seed = state["seed"]
            obs = self._table(OBSERVATIONS)
            observed = obs is not None and bool((obs["round"] == last).any())
            if last > 0 and not observed and self._rerun(sug, last, n, tgt, seed, filters,
                                                         policy.names):
                rows = self._batch_rows(sug[sug["round"] == last])
                _note(f"note: round {last} was suggested with the same request and nothing was "
                      "observed since: rewriting its batch")
            else:
                rnd = last + 1
                rows = self._new_batch(policy, tgt, n, oversample, filters, rnd,
                                       _round_seed(seed, rnd), progress)
                table = pd.DataFrame([{**{k: r[k] for k in ("round", "rank", "smiles")},
                                       "canonical": r["smiles"],
                                       **{f"target_{k}": r[f"target_{k}"] for k in policy.names},
                                       "seed": seed, "n": n, "filters": filters or "",
                                       "qed": r.get("qed"), "sa": r.get("sa"),
                                       "novel": r["novel"] if isinstance(r.get("novel"), bool)
                                       else None, "batch_json": json.dumps(r, default=_plain)}
                                      for r in rows])
                if len(table):
                    self._write_table(SUGGESTIONS, table if not len(sug) else pd.concat(
                        [sug, table], ignore_index=True))
                self._record(state, {"command": "suggest", "round": rnd, "n": len(rows),
                                     "target": [float(x) for x in tgt]})
            if out:
                from dt.generate.outputs import write_csv

                write_csv(out, rows, list(rows[0]) if rows else ["smiles"])
            return rows

    def _default_target(self, policy) -> np.ndarray:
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

    @staticmethod
    def _rerun(sug: pd.DataFrame, rnd: int, n: int, tgt: np.ndarray, seed: int,
               filters: str | None, names: list[str]) -> bool:
        """Whether the last round asked the same, so a rerun rewrites its batch."""
        last = sug[sug["round"] == rnd]
        if not len(last):
            return False
        row = last.iloc[0]
        same_target = all(np.isclose(row.get(f"target_{k}", np.nan), t) for k, t in
                          zip(names, tgt))
        return bool(same_target and int(row["n"]) == n and int(row["seed"]) == seed
                    and row["filters"] == (filters or ""))

    def _new_batch(self, policy, tgt: np.ndarray, n: int, oversample: int,
                   filters: str | None, rnd: int, seed: int, progress: bool) -> list[dict]:
        from dt.data.dataset import load_training_molecules
        from dt.generate.outputs import compound_rows
        from dt.generate.policy import SamplingError
        from dt.generate.rollout import SamplingConfig
        from dt.mdp.scorer import Scorer, ScoringError
        from dt.generate.selection import Acceptance, draw

        obs, sug = self._table(OBSERVATIONS), self.suggestions()
        seen = set(sug["canonical"]) | (set(obs["canonical"]) if obs is not None else set())
        pool, keys = [], set()
        scorer = Scorer(policy.objectives, workers=0)
        try:
            accept = Acceptance(policy, filters=filters,
                                training=load_training_molecules(self.model_dir))
            for attempt in range(3):  # more draws when too few new molecules come out
                cfg = SamplingConfig(seed=seed + 104_729 * attempt, batch_size=256)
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
            _note(f"warning: only {len(pool)} new molecules came out of the model; the batch "
                  f"has {len(pool)} rather than {n}")
        picked = diverse_subset([r.smiles for r in pool], n, seed)
        chosen = [pool[i] for i in picked]
        rows = compound_rows(policy, chosen, load_training_molecules(self.model_dir))
        return [{"round": rnd, "rank": i + 1, **row} for i, row in enumerate(rows)]

    @staticmethod
    def _batch_rows(table: pd.DataFrame) -> list[dict]:
        return [json.loads(s) for s in table.sort_values("rank")["batch_json"]]

    # -- update -----------------------------------------------------------------------------

    def update(self, steps: int | None = None, minutes: float | None = None,
               progress: bool = True) -> dict:
        """Rebuild the dataset from every observation, fine-tune, and swap the new model in
        (see the module docstring); returns the new model's stamp."""
        with self.lock("update"):
            state = self.state()
            settings = UpdateSettings(**state["settings"])
            if steps is not None:
                settings.steps = steps
            if minutes is not None:
                settings.minutes = minutes
            _check_settings(settings)
            stamp = self._train(state, settings, progress=progress)
            self._record(state, {"command": "update", "model_version": stamp["version"],
                                 "observations": stamp["observations"], "steps": stamp["steps"]})
            return stamp

    def _train(self, state: dict, settings: UpdateSettings, dataset: str | None = None,
               progress: bool = True) -> dict:
        """Build (unless ``dataset`` is given) and train in a temporary directory of W, then
        swap the model in. Caller holds the lock."""
        from dt.data.dataset import load_trajectories
        from dt.train.prior import PriorError
        from dt.data.builder import BuildConfig, build_dataset
        from dt.train.trainer import (DTTrainingArguments, ModelArguments, TimeBudgetCallback,
                                 TrainingError, train)

        obs = self.observations()
        columns = self.measured_columns()
        usable = obs[obs[columns].notna().all(axis=1)] if len(obs) else obs
        if dataset is None and usable["canonical"].nunique() < 2:
            raise WorkbenchError(f"nothing to train on: {len(usable)} usable observations "
                                 "(observe some results first)")
        tmp = Path(tempfile.mkdtemp(prefix=f".update-{os.getpid()}-", dir=self.dir))
        left_out = (0, [])
        without_proxy = ""  # why this update's build fitted no proxy though the bench has one
        try:
            if dataset is None:
                csv_path = tmp / "observations.csv"
                usable[["canonical", *columns]].rename(columns={"canonical": "smiles"}).to_csv(
                    csv_path, index=False)
                kw = {"proxy": True} if state.get("proxy") and _build_has_proxy() else {}
                misfits, tokens = _prior_misfits(list(usable["canonical"].unique()),
                                                 settings.init_from, settings.augment,
                                                 state["seed"])
                if misfits:  # one odd molecule must not cost the whole model its prior
                    (tmp / "exclude.smi").write_text("\n".join(misfits) + "\n")
                    kw["exclude"] = str(tmp / "exclude.smi")
                    left_out = (len(misfits), sorted(tokens))
                dataset = str(tmp / "data")

                def build(**kw) -> None:
                    build_dataset(BuildConfig(
                        input=str(csv_path), objective=str(self.dir / OBJECTIVE_FILE),
                        out=dataset, augment=settings.augment, workers=settings.workers,
                        seed=state["seed"], val_fraction=settings.val_fraction,
                        progress=progress, **kw))
                try:
                    build(**kw)
                except BuildError as err:
                    # An early round may have too few molecules to fit a proxy: train this
                    # update as a workbench without one (R̂ held) rather than not at all.
                    if not (kw.get("proxy") and str(err).startswith("--proxy needs")):
                        raise
                    kw.pop("proxy")
                    without_proxy = str(err)
                    build(**kw)
            data = load_trajectories(dataset)
            args = DTTrainingArguments(
                output_dir=str(tmp / MODEL_DIR), max_steps=settings.steps,
                per_device_train_batch_size=settings.batch_size,
                learning_rate=settings.learning_rate, eval_strategy="no", save_strategy="no",
                logging_steps=max(1, settings.steps // 10), seed=state["seed"],
                report_to="none", disable_tqdm=not progress)
            model_args = ModelArguments(
                hidden_size=settings.hidden_size, n_layer=settings.n_layer,
                n_head=settings.n_head, init_from=settings.init_from,
                return_dropout=settings.return_dropout)
            warm = WarmStart(self.model_dir)
            result = train(data, model_args, args, callbacks=[
                TimeBudgetCallback(60 * settings.minutes), warm])
        except (BuildError, TrainingError, PriorError) as err:
            shutil.rmtree(tmp, ignore_errors=True)
            raise WorkbenchError(str(err)) from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        old = self.model_stamp() or {}
        stamp = {"version": int(old.get("version", -1)) + 1, "trained_at": _now(),
                 "observations": int(len(usable)), "molecules": int(usable["canonical"].nunique())
                 if len(usable) else len(data.train), "rounds": self.last_round(),
                 "steps": result.steps, "train_seconds": round(result.train_runtime_s, 1),
                 "init": result.init, "warm_start": warm.note,
                 "validation_loss": result.eval.get("eval_loss"),
                 "proxy": bool(state.get("proxy") and _build_has_proxy()
                               and not without_proxy),
                 "left_out": {"molecules": left_out[0], "tokens": left_out[1]}}
        if without_proxy:
            _note(f"note: this update fitted no proxy ({without_proxy}); its model holds the "
                  "measured objectives' returns-to-go, and a later update with more "
                  "observations fits one")
        if result.init.startswith("from scratch") and settings.init_from == "auto":
            _note(f"note: this update trained from scratch, not from the prior ({result.init}); "
                  "its compounds will be far less drug-like")
        if left_out[0]:
            _note(f"note: {left_out[0]} observed molecule(s) left out of training: their "
                  f"SELFIES use {', '.join(left_out[1])}, which the prior lacks (kept as "
                  "observations)")
        write_text_atomic(tmp / MODEL_DIR / MODEL_STAMP, json.dumps(stamp, indent=2) + "\n")
        self._swap_model(tmp / MODEL_DIR)
        shutil.rmtree(tmp, ignore_errors=True)
        return stamp

    def _swap_model(self, new: Path) -> None:
        """``new`` becomes W/model by two renames; the old model is removed after."""
        if self.model_dir.exists():
            old = self.dir / f".{MODEL_DIR}.old-{os.getpid()}"
            self.model_dir.rename(old)
            new.rename(self.model_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            new.rename(self.model_dir)

    # -- status -----------------------------------------------------------------------------

    def status(self, png: bool = True) -> dict:
        """Rounds, observations, the best per objective and per round, the model's stamp;
        writes W/progress.png when ``png``. Takes no lock (see the module docstring)."""
        state = self.state()
        objectives = self.objectives()
        measured = objectives.measured_objectives
        obs, sug = self.observations(), self.suggestions()
        rounds = self.last_round()
        per_round = []
        for r in range(rounds + 1):
            here = obs[obs["round"] <= r] if len(obs) else obs
            this = obs[obs["round"] == r] if len(obs) else obs
            entry = {"round": r, "suggested": int((sug["round"] == r).sum()) if len(sug) else 0,
                     "observed": int(len(this))}
            for m in measured:
                entry[m.name] = {"best": _best(this[m.column], m.sign),
                                 "top10_mean": _top_mean(this[m.column], m.sign),
                                 "best_so_far": _best(here[m.column], m.sign),
                                 "top10_so_far": _top_mean(here[m.column], m.sign)}
            per_round.append(entry)
        best = {}
        for m in measured:
            vals = obs[m.column].to_numpy(dtype=np.float64) if len(obs) else np.zeros(0)
            if np.isfinite(vals).any():
                i = int(np.nanargmax(vals * m.sign))
                best[m.name] = {"value": float(vals[i]), "smiles": obs["canonical"].iloc[i],
                                "round": int(obs["round"].iloc[i])}
        out = {"dir": str(self.dir), "rounds": rounds, "observations": int(len(obs)),
               "molecules": int(obs["canonical"].nunique()) if len(obs) else 0,
               "suggested": int(len(sug)),
               "unsuggested_observations": int((~obs["suggested"]).sum()) if len(obs)
               and "suggested" in obs else 0,
               "objectives": [m.name for m in measured], "best": best, "per_round": per_round,
               "model": self.model_stamp(), "seed": state["seed"]}
        if png and len(obs):
            out["png"] = str(self.dir / PROGRESS_PNG)
            plot_progress(out["png"], obs, measured)
        return out


def WarmStart(model_dir: Path):
    """A ``TrainerCallback`` that, as training begins, loads the weights of the model in
    ``model_dir`` into the freshly built one when they fit (same grammar tokens, state
    features and tensor shapes), so that an update continues from the current model instead of
    starting again from the prior. ``.note`` says what happened."""
    from transformers import TrainerCallback

    class _WarmStart(TrainerCallback):
        def __init__(self):
            self.note = "none (no current model)"

        def on_train_begin(self, args, state, control, model=None, **kwargs):
            weights = model_dir / "model.safetensors"
            config = model_dir / "config.json"
            if model is None or not weights.is_file() or not config.is_file():
                return
            from safetensors.torch import load_file

            try:
                meta = json.loads(config.read_text()).get("metadata", {})
                current = load_file(str(weights))
            except (OSError, ValueError) as err:
                self.note = f"none (cannot read the current model: {err})"
                return
            new_meta = model.config.metadata
            own = model.state_dict()
            if (meta.get("grammar", {}).get("tokens") != new_meta["grammar"]["tokens"]
                    or meta.get("features", {}).get("names") != new_meta["features"]["names"]
                    or set(current) != set(own)
                    or any(current[k].shape != own[k].shape for k in own)):
                self.note = "none (the current model does not fit the new data's layout)"
                return
            model.load_state_dict(current)  # copies in place: the optimizer keeps its tensors
            self.note = "the current model"

    return _WarmStart()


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


def plot_progress(path: str, obs: pd.DataFrame, measured: list) -> None:
    """PNG of each measured objective by round: every observed value, the best so far and
    the top-10 mean so far; written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = np.arange(int(obs["round"].max()) + 1)
    fig, axes = plt.subplots(1, len(measured), figsize=(5.5 * len(measured), 4), dpi=110,
                             squeeze=False)
    jitter = np.random.default_rng(0).uniform(-0.15, 0.15, len(obs))
    for ax, m in zip(axes[0], measured):
        y = obs[m.column].to_numpy(dtype=np.float64)
        ax.scatter(obs["round"].to_numpy() + jitter, y, s=6, alpha=0.3, label="observed")
        so_far = [obs[m.column][obs["round"] <= r] for r in rounds]
        ax.plot(rounds, [_best(v, m.sign) for v in so_far], "o-", label="best so far")
        ax.plot(rounds, [_top_mean(v, m.sign) for v in so_far], "s-",
                label=f"top-{TOP_K} mean so far")
        ax.set_xlabel("round (0: initial logs)")
        ax.set_ylabel(m.name + (f" ({m.units})" if m.units else ""))
        ax.set_xticks(rounds)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("molDT workbench: progress by round")
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _prior_misfits(smiles: list[str], init_from: str, augment: int = 1, seed: int = 0
                   ) -> tuple[list[str], set[str]]:
    """The molecules whose SELFIES, in any of the ``augment`` atom orderings the build will
    write (``dt.data.builder.encode_molecule``, the same seed), use a token the prior of
    ``init_from`` ("auto": the shipped one; "none": no prior) lacks or uses it in a role the
    prior never saw it in, and those tokens. A build that kept one of them would not fit the
    prior and would train from scratch (dt.train.trainer.choose_prior)."""
    from dt.mdp.grammar import GrammarError
    from dt.train.prior import DEFAULT_PRIOR
    from dt.mdp.tokens import token_roles
    from dt.data.builder import encode_molecule

    if init_from == "none":
        return [], set()
    config = Path(DEFAULT_PRIOR if init_from == "auto" else init_from) / "config.json"
    try:
        grammar = json.loads(config.read_text())["metadata"]["grammar"]
    except (OSError, ValueError, KeyError):
        return [], set()  # no readable prior: the build and training decide
    roles = {role: set(tokens) for role, tokens in grammar["roles"].items()}
    max_length = int(grammar.get("max_length", 60))
    out, tokens = [], set()
    for smi in smiles:
        try:
            _, symbol_lists = encode_molecule(smi, augment, seed, max_length)
        except GrammarError:
            continue  # the build rejects it anyway, and counts why
        lacking = {t for symbols in symbol_lists for t, role in token_roles(symbols)
                   if t not in roles.get(role, ())}
        if lacking:
            out.append(smi)
            tokens |= lacking
    return out, tokens


_TEMP_PREFIXES = (".update-", f".{MODEL_DIR}.new-", f".{MODEL_DIR}.old-",
                  *(f".{f}." for f in (STATE_FILE, OBJECTIVE_FILE, OBSERVATIONS, SUGGESTIONS)))
_STALE_PNG_S = 600.0  # status writes its PNG without the lock: only an old temp one is stale


def _own_leftover(path: Path) -> bool:
    """Whether ``path`` (an entry of W) is a temporary entry of a workbench command: the
    update's work directory, a model being swapped, an atomic write's temporary file (a
    status PNG's only once it is old: status runs beside locked commands)."""
    name = path.name
    if name.startswith(_TEMP_PREFIXES):
        return True
    if name.startswith(f".{PROGRESS_PNG}."):
        try:
            return time.time() - path.stat().st_mtime > _STALE_PNG_S
        except OSError:
            return False
    return False


def _init_leftover(path: Path) -> bool:
    """Whether an entry of a directory without workbench.json can be what an interrupted init
    left (then a new init may clear it)."""
    return (path.name == LOCK_FILE or _own_leftover(path)
            or path.name in (OBJECTIVE_FILE, OBSERVATIONS, SUGGESTIONS, MODEL_DIR))


def _plain(x):
    """JSON for numpy scalars (a batch row is stored as JSON text)."""
    return x.item() if hasattr(x, "item") else str(x)


def _build_has_proxy() -> bool:
    """Whether this molDT's dataset builds can fit a learned proxy (BuildConfig.proxy)."""
    from dt.data.builder import BuildConfig

    return "proxy" in {f.name for f in dataclasses.fields(BuildConfig)}


def _check_settings(s: UpdateSettings) -> None:
    if s.steps < 1 or s.batch_size < 1 or s.augment < 1 or s.workers < 1:
        raise WorkbenchError("--steps, --batch_size, --augment and --workers must be at least 1")
    if not s.minutes > 0 or not s.learning_rate > 0:
        raise WorkbenchError("--minutes and --learning_rate must be positive")
    if not 0 <= s.val_fraction < 1 or not 0 <= s.return_dropout < 1:
        raise WorkbenchError("--val_fraction and --return_dropout must lie in [0, 1)")


def _csv_columns(path: Path) -> list[str] | None:
    """The header of a CSV file (optionally gzipped), stripped; None for another format or
    an empty file."""
    import csv
    import gzip

    if ".csv" not in [s.lower() for s in path.suffixes]:
        return None
    try:
        opener = gzip.open if path.suffix.lower() == ".gz" else open
        with opener(path, "rt", encoding="utf-8", errors="replace", newline="") as f:
            header = next(csv.reader(f), None)
    except (OSError, EOFError) as err:
        raise WorkbenchError(f"cannot read {path}: {err}") from None
    return None if header is None else [h.strip() for h in header]
