"""Fault injection: specifications, the hooks of ``flightstack fly`` and the fault scenarios of docs/reliability.md.

One option, ``--fault SPEC`` (:mod:`~flightstack.faults.spec`), is shared by ``flightstack fly``, ``flightstack
emulate`` and ``flightstack onboard``; ``fly`` hands each fault to the layer that injects it (the emulator, one onboard
process, or itself: :mod:`~flightstack.faults.network`). :mod:`~flightstack.faults.judge` reads a run folder back and
:mod:`~flightstack.faults.scenarios` runs the scenarios (``flightstack faults``). Import the submodules directly; this
package imports nothing itself.
"""
