"""Plumbing every layer shares: atomic file writes (``files``), settings fields (``settings``),
the command line read from settings dataclasses (``parser``), the progress switch
(``progress``), the scripts' conventions (``cli``: Ctrl-C, progress bars, storage errors) and
the one worker pool (``workers``).

Imports nothing else from ``dt``; everything else may import it.
"""
