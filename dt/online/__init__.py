"""The online side: the edit MDP as a Gymnasium environment (``env``), what online agents
share (``agents``), one file per algorithm (``reinforce``, ``a2c``, ``ppo``, ``reinvent``,
``odt``) and what an online run writes (``outputs``).

May import everything below it, up to ``dt.generate``.
"""
