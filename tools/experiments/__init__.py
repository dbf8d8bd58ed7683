"""``cell experiments``: the thesis's experiments reproduced, on virtual time.

The interface each experiment follows is in :mod:`tools.experiments.base`; the runner that
writes ``report.md``, the plots and ``results.json`` is :mod:`tools.experiments.runner`.
"""
