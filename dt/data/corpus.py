"""Corpora: reading molecule files (SMILES, CSV, SDF; optionally gzipped) as a stream,
with the measured values logged beside each molecule (CSV columns, SDF properties).

The first stage of the data flow: corpus -> trajectories (``dt.data.builder``) -> dataset
(``dt.data.dataset``). ``BuildError`` is the one-line, user-facing error of every stage that reads
or writes data.
"""

from __future__ import annotations

import csv
import gzip
import io
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from rdkit import Chem
from tqdm.auto import tqdm

from dt.chem.molecules import canonical_smiles, quiet_rdkit
from dt.utils.cli import bar_options

DEFAULT_CORPUS = Path(__file__).resolve().parents[2] / "data" / "default_corpus.smi.gz"


class BuildError(ValueError):
    """A user-facing, one-line error about input data or a dataset (it stops a build or a
    load)."""


def open_text(path: str | Path) -> io.TextIOBase:
    """A text file, optionally gzipped, opened for reading as every corpus reader reads it:
    UTF-8 with a byte-order mark at its start dropped (spreadsheets write one before the
    header), or UTF-16 when such a mark says so; undecodable bytes replaced. Raises OSError
    (and gzip.BadGzipFile) as ``open`` does."""
    path = Path(path)
    binary = gzip.open(path, "rb") if path.suffix.lower() == ".gz" else open(path, "rb")
    try:
        head = binary.peek(2)[:2] if hasattr(binary, "peek") else b""
    except BaseException:
        binary.close()
        raise
    # "utf-8-sig" drops a UTF-8 mark; "utf-16" reads its mark and drops it
    encoding = "utf-16" if head in (b"\xff\xfe", b"\xfe\xff") else "utf-8-sig"
    return io.TextIOWrapper(binary, encoding=encoding, errors="replace")


def _blank(fields: Sequence[str]) -> bool:
    """Whether a line or CSV row holds nothing (a blank line is no molecule: it is neither
    counted nor read towards --max_molecules)."""
    return not any(f.strip() for f in fields)


_FORMATS = (".smi", ".txt", ".csv", ".sdf")
# Cells that mean "no value" in the tables people export (pandas writes "" or "NaN").
_MISSING = frozenset({"", "na", "n/a", "nan", "null", "none"})


def input_format(path: str | Path) -> str:
    """The format of a corpus file from its name: ".smi" (also for .txt), ".csv" or ".sdf",
    a ".gz" ending ignored. Raises BuildError for any other name."""
    path = Path(path)
    suffixes = [s.lower() for s in path.suffixes if s.lower() != ".gz"]
    kind = suffixes[-1] if suffixes else ""
    if kind not in _FORMATS:
        raise BuildError(f"unknown input format {path.name}: use .smi, .csv or .sdf (optionally .gz)")
    return ".smi" if kind == ".txt" else kind


def _csv_rows(f: io.TextIOBase) -> Iterator[list[str]]:
    """The rows of a CSV file that hold something (blank rows skipped)."""
    return (row for row in csv.reader(f) if not _blank(row))


def _csv_header(path: Path) -> list[str] | None:
    with open_text(path) as f:
        return next(_csv_rows(f), None)


def read_records(path: str | Path, columns: Sequence[str] = ()
                 ) -> Iterator[tuple[str | None, tuple[str | None, ...]]]:
    """Stream (SMILES, values) pairs from a corpus file, one per molecule, without loading it.

    ``values`` holds the raw text of each of ``columns`` for that molecule: a CSV cell, or an
    SDF property; None where a row is too short or a record lacks the property. The SMILES is
    as :func:`read_smiles` gives it. The file is checked before this returns (not on the
    first ``next``): BuildError for a missing or unreadable file, an unknown format,
    ``columns`` asked of a SMILES file (it has none), a CSV without a smiles column or
    without one of ``columns`` (the message names the columns present).
    """
    path = Path(path)
    if not path.is_file():
        raise BuildError(f"input not found: {path}")
    kind = input_format(path)
    columns = tuple(columns)
    if columns and kind == ".smi":
        raise BuildError(f"{path.name} is a SMILES file, which has no columns: a measured "
                         f"objective (column={columns[0]}) needs a .csv or .sdf input")
    if kind == ".csv":
        try:
            header = _csv_header(path)
        except (OSError, EOFError, UnicodeError, gzip.BadGzipFile) as err:
            raise BuildError(f"cannot read {path}: {err}") from None
        if header is not None:
            names = [h.strip() for h in header]
            if "smiles" not in [n.lower() for n in names]:
                raise BuildError(f"{path.name}: no 'smiles' column (columns: {', '.join(header)})")
            for c in columns:
                if c not in names:
                    raise BuildError(f"{path.name}: no column {c!r} for column={c} (columns: "
                                     f"{', '.join(names)})")
    return _records(path, kind, columns)


def _records(path: Path, kind: str, columns: tuple[str, ...]
             ) -> Iterator[tuple[str | None, tuple[str | None, ...]]]:
    try:
        if kind == ".sdf":
            handle = gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")
            with handle, quiet_rdkit():
                for mol in Chem.ForwardSDMolSupplier(handle):
                    if mol is None:  # an unreadable record: no molecule, no properties
                        yield None, (None,) * len(columns)
                        continue
                    yield Chem.MolToSmiles(mol), tuple(mol.GetProp(c) if mol.HasProp(c)
                                                       else None for c in columns)
        elif kind == ".csv":
            with open_text(path) as f:
                reader = _csv_rows(f)
                header = next(reader, None)
                if header is None:
                    return
                names = [h.strip() for h in header]
                col = [n.lower() for n in names].index("smiles")
                wanted = [names.index(c) for c in columns]
                for row in reader:
                    yield (row[col].strip() if len(row) > col else None,
                           tuple(row[j] if len(row) > j else None for j in wanted))
        else:
            with open_text(path) as f:
                first = True
                for line in f:
                    fields = line.split()
                    if not fields:
                        continue  # a blank line is not a molecule
                    if first and fields[0].lower() == "smiles":
                        first = False
                        continue  # a header line is not a molecule
                    first = False
                    yield fields[0], ()
    except (OSError, EOFError, UnicodeError, gzip.BadGzipFile) as err:
        raise BuildError(f"cannot read {path}: {err}") from None


def read_smiles(path: str | Path) -> Iterator[str | None]:
    """Stream SMILES strings from a corpus file, one per molecule, without loading it.

    Formats, optionally gzipped: ``.smi``/``.txt`` (first whitespace-separated field of each
    line; a header line "smiles" is skipped), ``.csv`` (the column named smiles, any case;
    a row whose SMILES cell is empty yields "") and ``.sdf`` (records RDKit cannot read yield
    None, counted as unparseable). Text is read by :func:`open_text` (a byte-order mark is
    dropped); blank lines and blank CSV rows are skipped: they are not molecules.
    Raises BuildError (on the first ``next``) for a missing or unreadable file or an
    unknown format.
    """
    for smiles, _ in read_records(path):
        yield smiles


def parse_value(text: str | None) -> float:
    """The number in a measured-value cell (blanks around it ignored); NaN when the cell is
    missing or empty or says so ("NA", "n/a", "NaN", "null", "none", any case). Raises
    ValueError for any other text that is not a finite number (">10", "active", "inf")."""
    if text is None or text.strip().lower() in _MISSING:
        return float("nan")
    value = float(text)  # ValueError for text
    if not np.isfinite(value):
        raise ValueError(f"not a finite number: {text!r}")
    return value


def sdf_properties(path: str | Path, records: int = 100) -> list[str]:
    """The property names of the first ``records`` records of an SDF file, in the order
    first seen (for an error message that names what the file has); [] if unreadable."""
    path = Path(path)
    seen: dict[str, None] = {}
    try:
        handle = gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")
        with handle, quiet_rdkit():
            for i, mol in enumerate(Chem.ForwardSDMolSupplier(handle)):
                if i >= records:
                    break
                if mol is not None:
                    seen.update(dict.fromkeys(mol.GetPropNames()))
    except (OSError, EOFError, gzip.BadGzipFile):
        return []
    return list(seen)


def sample_smiles(path: str | Path, n: int, seed: int) -> list[str]:
    """A seeded random sample of ``n`` non-empty entries of a corpus (all when it has fewer),
    in file order: the reference sets of benchmarks and model cards. Raises BuildError as
    :func:`read_smiles` does."""
    smiles = [s for s in read_smiles(path) if s]
    rows = np.random.default_rng(seed).choice(len(smiles), min(n, len(smiles)), replace=False)
    return [smiles[i] for i in np.sort(rows)]


def canonical_set(path: str | Path, progress: bool = False) -> set[str]:
    """Canonical SMILES of every parseable molecule of a corpus (an --exclude set), with a
    progress bar if asked. Raises BuildError as :func:`read_smiles` does."""
    out = set()
    for smi in tqdm(read_smiles(path), desc=f"reading {Path(path).name}", unit="mol",
                    disable=not progress, **bar_options()):
        canonical = canonical_smiles(smi) if smi else None
        if canonical is not None:
            out.add(canonical)
    return out
