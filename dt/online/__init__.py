"""The online side: the edit MDP as a Gymnasium environment (``env``), what online agents
share (``agents``), the methods by name and their settings (``methods``, ``settings``: light,
so that ``online.py --help`` answers before torch loads), one file per algorithm
(``reinforce``, ``a2c``, ``ppo``, ``reinvent``, ``odt``, with ``buffer`` for the ODT replay
buffer) and what an online run writes (``outputs``).

May import everything below it, up to ``dt.generate``.
"""
