"""Controllers behind one interface: see :mod:`attclf.control.base`."""

from attclf.control.base import Controller, Observation

__all__ = ["Controller", "Observation"]
