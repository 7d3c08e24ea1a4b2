"""One vehicle's onboard process (``flightstack onboard``): :class:`Onboard` runs the loop
(:mod:`flightstack.onboard.process`), :class:`OnboardConfig` is what it is given (:mod:`flightstack.onboard.config`),
:class:`~flightstack.onboard.phases.MissionPhases` its flight phases (:mod:`flightstack.onboard.phases`)."""

from flightstack.onboard.config import NEIGHBOUR_MCAST, OnboardConfig, OnboardError, default_links
from flightstack.onboard.process import TICK_PARTS, Onboard

__all__ = ["NEIGHBOUR_MCAST", "TICK_PARTS", "Onboard", "OnboardConfig", "OnboardError", "default_links"]
