"""PX4-like MAVLink emulator: every vehicle of a mission in one physics world, each its own MAVLink system.

Entry point: :class:`~flightstack.emulator.emulator.Emulator` (``flightstack emulate``), set up by
:class:`~flightstack.emulator.config.EmulatorConfig`. Modules: ``autopilot`` (PX4 commander/navigator logic),
``control`` (rate/attitude/position loops, allocation, thrust curve), ``vehicle`` (MAVLink links: what a vehicle
answers and streams), ``setpoints`` (offboard setpoint messages -> setpoints), ``status`` (HEARTBEAT, SYS_STATUS and
the other status messages), ``telemetry`` (ENU/FLU truth -> NED/FRD messages), ``mocap`` (motion capture stream),
``physics`` (the world with a floor), ``truth`` (the ground-truth tables), ``params`` (the parameter table).
"""
