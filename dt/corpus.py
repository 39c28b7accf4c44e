"""Corpora: reading molecule files (SMILES, CSV, SDF; optionally gzipped) as a stream.

The first stage of the data flow: corpus -> trajectories (``dt.trajectories``) -> dataset
(``dt.dataset``). ``BuildError`` is the one-line, user-facing error of every stage that reads
or writes data.
"""

from __future__ import annotations

import csv
import gzip
import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rdkit import Chem
from tqdm.auto import tqdm

from dt.chem import canonical_smiles, quiet_rdkit
from dt.cli import bar_options

DEFAULT_CORPUS = Path(__file__).resolve().parent.parent / "data" / "default_corpus.smi.gz"


class BuildError(ValueError):
    """A user-facing, one-line error about input data or a dataset (it stops a build or a
    load)."""


def _open_text(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def read_smiles(path: str | Path) -> Iterator[str | None]:
    """Stream SMILES strings from a corpus file, one per molecule, without loading it.

    Formats, optionally gzipped: ``.smi``/``.txt`` (first whitespace-separated field of each
    line; a header line "smiles" is skipped), ``.csv`` (the column named smiles, any case)
    and ``.sdf`` (records RDKit cannot read yield None, counted as unparseable).
    Raises BuildError for a missing or unreadable file or an unknown format.
    """
    path = Path(path)
    if not path.is_file():
        raise BuildError(f"input not found: {path}")
    suffixes = [s.lower() for s in path.suffixes if s.lower() != ".gz"]
    kind = suffixes[-1] if suffixes else ""
    if kind not in (".smi", ".txt", ".csv", ".sdf"):
        raise BuildError(f"unknown input format {path.name}: use .smi, .csv or .sdf (optionally .gz)")
    try:
        if kind == ".sdf":
            handle = gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")
            with handle, quiet_rdkit():
                for mol in Chem.ForwardSDMolSupplier(handle):
                    yield None if mol is None else Chem.MolToSmiles(mol)
        elif kind == ".csv":
            with _open_text(path) as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header is None:
                    return
                cols = [h.strip().lower() for h in header]
                if "smiles" not in cols:
                    raise BuildError(f"{path.name}: no 'smiles' column (columns: {', '.join(header)})")
                col = cols.index("smiles")
                for row in reader:
                    yield row[col].strip() if len(row) > col else None
        else:
            with _open_text(path) as f:
                for i, line in enumerate(f):
                    fields = line.split()
                    if i == 0 and fields and fields[0].lower() == "smiles":
                        continue  # a header line is not a molecule
                    yield fields[0] if fields else ""  # "": a blank line, counted as such
    except (OSError, EOFError, UnicodeError, gzip.BadGzipFile) as err:
        raise BuildError(f"cannot read {path}: {err}") from None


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
