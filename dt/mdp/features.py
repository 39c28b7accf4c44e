"""State features: the fixed-size float vector that describes a partial molecule.

The transformer never sees a molecule, only this vector (shape [D]). It has three parts:

* grammar state (6): atoms so far, open branches, free bonds at the attachment point,
  reading an index, main chain saturated, steps taken — what the next token will mean;
* chemistry (12 + K): element counts, rings, aromatic rings, heavy atoms, the sum of
  chain bond orders, and the current value of each of the K objectives (so the model
  knows where it stands);
* a small Morgan count fingerprint (radius 2, folded to 32 bins, log1p counts).

Features are stored raw in the dataset; their mean and standard deviation over the
training split are recorded in ``features.json`` and applied in ``dt.data.sequences``.
The empty molecule (before the first action) has all chemistry features 0.
"""

from __future__ import annotations

import numpy as np
from rdkit.Chem import rdFingerprintGenerator, rdMolDescriptors

from dt.mdp.tokens import GrammarState

FEATURES_VERSION = 1
FP_BITS = 32
FP_RADIUS = 2
_ELEMENT_SLOT = {"C": 0, "N": 1, "O": 2, "S": 3, "F": 4, "Cl": 5, "Br": 6}  # else "other" (7)
GRAMMAR_FEATURES = ["atoms", "depth", "free_bonds", "reading_index", "saturated", "step"]
CHEM_FEATURES = ["n_C", "n_N", "n_O", "n_S", "n_F", "n_Cl", "n_Br", "n_other", "rings",
                 "aromatic_rings", "heavy_atoms", "chain_bond_order_sum"]

_FPGEN = rdFingerprintGenerator.GetMorganGenerator(radius=FP_RADIUS, fpSize=FP_BITS)


def feature_names(objective_names: list[str]) -> list[str]:
    """Names of the D entries of a state vector, in order."""
    return ([*GRAMMAR_FEATURES, *CHEM_FEATURES, *(f"obj_{n}" for n in objective_names),
             *(f"fp_{i}" for i in range(FP_BITS))])


def describe_features(objective_names: list[str]) -> dict:
    """The JSON description saved with datasets and models."""
    names = feature_names(objective_names)
    return {"version": FEATURES_VERSION, "dim": len(names), "names": names,
            "fingerprint": {"type": "morgan_count", "radius": FP_RADIUS, "bins": FP_BITS,
                            "transform": "log1p"}}


def chem_features(state: GrammarState, values: np.ndarray) -> np.ndarray:
    """The molecule-dependent part [12 + K + FP_BITS] (float32) of a state's features.

    It changes only when an action changes the molecule, so callers keep it across steps
    that do not (about a quarter of all steps). ``values`` [K] are the objective values of
    the molecule (0 for the empty molecule). A molecule RDKit rejects gets zeros.
    """
    k = len(values)
    out = np.zeros(len(CHEM_FEATURES) + k + FP_BITS, dtype=np.float32)
    mol = state.mol()
    if mol is None:
        return out
    for tok in state.atoms:  # element counts from the grammar's own atom list: no RDKit loop
        z = tok.element
        out[_ELEMENT_SLOT.get(z, 7)] += 1
    out[8] = mol.GetRingInfo().NumRings()
    out[9] = rdMolDescriptors.CalcNumAromaticRings(mol)
    out[10] = state.num_atoms
    out[11] = sum(state.bond_count) / 2  # chain bond orders (kekulé), a size/unsaturation cue
    base = len(CHEM_FEATURES)
    out[base:base + k] = np.where(values == values, values, 0.0)  # NaN -> 0, cheaply
    out[base + k:] = np.log1p(_FPGEN.GetCountFingerprintAsNumPy(mol))
    return out


def state_features(state: GrammarState, chem: np.ndarray) -> np.ndarray:
    """Full feature vector [D] (float32): the grammar part of ``state`` + ``chem``, the
    output of :func:`chem_features` for the state's current molecule."""
    grammar = np.array([state.num_atoms, state.depth, state.free_bonds,
                        float(state.reading_index), float(state.done), len(state.actions)],
                       dtype=np.float32)
    return np.concatenate([grammar, chem])
