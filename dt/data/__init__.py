"""Data in and on disk: reading corpora and logs (``corpus``, ``measured``), the dataset
builder (``builder``, with ``ray_engine`` for Ray Data), the on-disk format and its card
(``dataset``, ``card``), token sequences and the collator (``sequences``) and what the corpus
allows a compound (``limits``).

May import ``dt.utils``, ``dt.chem`` and ``dt.mdp``.
"""
