"""Learned scorers of compounds: fragment and skeleton descriptors (``descriptors``), count
fingerprints and their MinMax kernel (``minmax``), the kernel regressor (``kernel``) and the
fit / save / load / choose interface the screen uses (``surrogate``).

May import ``dt.utils``, ``dt.chem``, ``dt.mdp`` and ``dt.data``.
"""
