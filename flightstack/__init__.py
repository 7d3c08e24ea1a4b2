"""flightstack: decentralized ECBF-NMPC for PX4 quadrotor teams.

The package follows the control loop: ``config`` -> ``model`` -> ``control`` (ECBF-NMPC) -> ``sim`` (batch
simulation); ``estimation``, ``comms``, ``bridge`` and ``emulator`` make up the onboard process and its PX4 stand-in.
"""

__version__ = "0.1.0"
