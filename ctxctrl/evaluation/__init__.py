"""Layer 5, above training: the comparison engine (comparison), the evaluation sections (evaluate, experiments),
their results, folders and the paper's reproduction; the ``ctxctrl evaluate`` command is
:mod:`ctxctrl.apps.evaluate_cli`.

Importing the package registers the sections of ``ctxctrl evaluate`` (:mod:`ctxctrl.evaluation.experiments`): they
are registered by :mod:`~ctxctrl.evaluation.evaluate`, imported here.
"""

from . import evaluate  # noqa: F401  (registers the sections)
