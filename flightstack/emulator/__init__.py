"""PX4-like MAVLink emulator: every vehicle of a mission in one physics world, each its own MAVLink system.

Entry point: :class:`~flightstack.emulator.emulator.Emulator` (``flightstack emulate``). Modules:
``autopilot`` (PX4 commander/navigator logic), ``control`` (rate/attitude/position loops, allocation, thrust curve),
``vehicle`` (MAVLink links and telemetry), ``telemetry`` (ENU/FLU truth -> NED/FRD messages), ``mocap`` (motion
capture stream), ``physics`` (the world with a floor), ``params`` (the parameter table).
"""
