"""Controllers behind one interface (:class:`Controller`): constant input, PID, NMPC, contextual."""
from .base import ConstantInput, Controller

__all__ = ["Controller", "ConstantInput"]
