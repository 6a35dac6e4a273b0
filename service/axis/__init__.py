"""One actuator axis: its lifecycle state, command rules, campaign runner and trial books."""

from piezo_ilc.service.axis.axis import Axis

__all__ = ["Axis"]
