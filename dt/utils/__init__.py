"""Plumbing every layer shares: atomic file writes (``files``), the command-line conventions
(``cli``) and worker processes (``workers``).

Imports nothing from ``dt``; everything else may import it.
"""
