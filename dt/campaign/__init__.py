"""Campaigns: the suggest/observe workbench (``workbench``) and hyper-parameter sweeps with
Ray Tune (``sweeps``).

May import every other layer; nothing in ``dt`` imports it.
"""
