"""Controllers behind one interface (:class:`Controller`): constant input, PID, NMPC, contextual.

Importing the package registers every controller kind (:mod:`ctxctrl.controllers.registry`): its kind modules are
imported here, the standard kinds first; a new kind module gets its line here.
"""

from .base import ConstantInput, Controller, Handover
from .nmpc import NMPC
from .pid import PID
from . import standard, fixed_pid, robust_nmpc, simc  # noqa: F401  (each registers its kinds)

__all__ = ["Controller", "ConstantInput", "Handover", "PID", "NMPC"]
