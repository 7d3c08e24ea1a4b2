"""In-process team simulation on simulated time: the physics world, safety and goal metrics, plots, the run loop.

Import the submodules (:mod:`~flightstack.sim.world`, :mod:`~flightstack.sim.metrics`, :mod:`~flightstack.sim.plots`,
:mod:`~flightstack.sim.run`) directly; this package imports nothing itself.
"""
