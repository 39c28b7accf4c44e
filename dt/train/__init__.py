"""Offline training: the Trainer subclass and its settings (``trainer``), priors and
fine-tuning from one (``prior``) and the safe loading of a checkpoint (``checkpoint``).

May import everything below it: ``dt.utils``, ``dt.chem``, ``dt.mdp``, ``dt.data``,
``dt.surrogates`` and ``dt.model``.
"""
