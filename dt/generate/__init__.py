"""Generation from a trained model: the loaded policy (``policy``), batched closed-loop
rollouts and the screen (``rollout``), which compounds to keep (``selection``), the
calibration of sampling defaults and the target map (``calibration``, ``target_map``),
evaluation sweeps and their report (``evaluation``, ``report``) and what generation writes
(``outputs``).

May import everything below it, up to ``dt.train``.
"""
