"""The RDKit layer: parsing and the one canonical SMILES (``molecules``), named scores of a
molecule (``scores``) and metrics of a set of molecules (``metrics``).

Knows nothing of the MDP, the model or the data on disk. May import ``dt.utils``.
"""
