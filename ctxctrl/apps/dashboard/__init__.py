"""The dashboard's helpers: what the pages in ``pages/`` compute beside the experiments, as plain functions of the
library's objects (no Streamlit); the tests call them directly (``tests/test_dashboard.py``).

- :mod:`~ctxctrl.apps.dashboard.results`: the committed output of ``ctxctrl evaluate`` per class
- :mod:`~ctxctrl.apps.dashboard.checkpoints`: a checkpoint's class, training record and sidebar caption
- :mod:`~ctxctrl.apps.dashboard.text`: the pages' words for a class (units, perturbation levels, the metrics)
- :mod:`~ctxctrl.apps.dashboard.display`: a run's saturation table and message, its episodes' line styles
- :mod:`~ctxctrl.apps.dashboard.downloads`: CSV downloads stamped with their scenario
- :mod:`~ctxctrl.apps.dashboard.limits`: per-class defaults and limits of the pages' inputs, what they offer
- :mod:`~ctxctrl.apps.dashboard.scenario`: a page's scenario as URL query parameters and as a JSON file
"""
