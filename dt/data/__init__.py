"""Data in and on disk: reading corpora and logs (``corpus``, ``measured``), the dataset
build (``settings`` for its flags, ``episodes`` for one molecule's logged episode, ``builder``
for the parallel build, ``ray_engine`` for Ray Data), the on-disk format and its card
(``dataset``, ``card``), token sequences and the collator (``sequences``) and what the corpus
allows a compound (``limits``).

May import ``dt.utils``, ``dt.chem`` and ``dt.mdp``.
"""
