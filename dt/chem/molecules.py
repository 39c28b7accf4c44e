"""RDKit helpers shared by every module: parsing, the one canonical SMILES, log silencing."""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator

import numpy as np
from rdkit import Chem, RDLogger


@contextlib.contextmanager
def quiet_rdkit() -> Iterator[None]:
    """Silence RDKit's C++ logger inside the block (parse failures are expected noise)."""
    RDLogger.DisableLog("rdApp.*")
    try:
        yield
    finally:
        RDLogger.EnableLog("rdApp.*")


def to_mol(smiles: str) -> Chem.Mol | None:
    """Parse and sanitise a SMILES string; returns None when RDKit cannot (never raises)."""
    if not smiles:
        return None
    with quiet_rdkit():
        try:
            return Chem.MolFromSmiles(smiles)
        except Exception:  # RDKit raises on a few pathological inputs instead of returning None
            return None


def canonical_smiles(mol_or_smiles: Chem.Mol | str, stereo: bool = False) -> str | None:
    """The project's single canonical form: RDKit canonical SMILES.

    Stereochemistry (and isotopes) are dropped unless ``stereo=True``: the default grammar
    and every objective here ignore them, so two stereoisomers are one molecule to molDT.
    Formal charges are kept. Returns None when the input does not parse.
    """
    mol = to_mol(mol_or_smiles) if isinstance(mol_or_smiles, str) else mol_or_smiles
    if mol is None:
        return None
    return Chem.MolToSmiles(mol, isomericSmiles=stereo)


def short_hashes(hashes: np.ndarray) -> np.ndarray:
    """The top 32 bits (int32 [N]) of :func:`molecule_hashes` values [N], for a record half
    the size: a query then falsely matches one of N recorded molecules with probability
    about N / 2**32 (2e-4 for a million). The order is kept, so sorted input stays sorted."""
    return (np.asarray(hashes, dtype=np.int64) >> 32).astype(np.int32)


def molecule_hashes(smiles: list[str]) -> np.ndarray:
    """Stable 64-bit hashes (int64 [N]) of SMILES strings, for compact membership records.

    Pass canonical SMILES (see :func:`canonical_smiles`); the hash is of the string itself.
    """
    return np.array([int.from_bytes(hashlib.blake2b(s.encode(), digest_size=8).digest(), "little",
                                    signed=True) for s in smiles], dtype=np.int64)
