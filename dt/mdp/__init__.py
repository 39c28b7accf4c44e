"""The molecular-edit MDP: SELFIES tokens and the edit grammar (``tokens``, ``grammar``), the
state features the model sees (``features``), objectives (``objectives``: the vector and its
spec; ``composite``: a computed score or aggregate; ``transforms``: desirability), the batched,
cached scorer (``scorer``) and learned proxies for measured objectives (``proxy``).

May import ``dt.utils`` and ``dt.chem``.
"""
