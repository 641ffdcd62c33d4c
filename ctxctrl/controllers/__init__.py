"""Controllers behind one interface (:class:`Controller`): constant input, PID, NMPC, contextual."""

from .base import ConstantInput, Controller, Handover
from .nmpc import NMPC
from .pid import PID

__all__ = ["Controller", "ConstantInput", "Handover", "PID", "NMPC"]
