# VOXL2-class 1.0 kg quadrotor (X configuration), the default vehicle of the shipped missions.
#
# SI units; body frame FLU (x forward, y left, z up), motors numbered as PX4's quad-X airframe
# (see flightstack/model/quadrotor.py). These are the parameters of the paper's setup and of the solver notes
# (m = 1 kg, J = diag(0.005, 0.005, 0.009), l = 0.15 m, c = 0.013 m, u_max = 6.13 N). For a real airframe,
# replace each value by your own measurement as described next to it.

name: voxl2_quad

# Take-off mass with battery, flight computer and motion-capture markers: weigh the ready-to-fly vehicle on a
# kitchen scale.
mass_kg: 1.0

# Principal moments of inertia about the FLU body axes (roll, pitch, yaw), kg m^2: from a bifilar/trifilar
# pendulum swing test of the assembled vehicle, or from the CAD model with component masses. The diagonal
# assumes a symmetric X frame (products of inertia neglected).
inertia_kg_m2: [0.005, 0.005, 0.009]

# Distance from the frame centre (centre of mass) to each motor axis, m: measured with a ruler or calliper on
# the frame. The moment arm about the x and y body axes is arm_length_m / sqrt(2) for an X frame.
arm_length_m: 0.15

# Thrust range of one motor with its propeller, N: from a thrust-stand curve (thrust vs. command) at full
# battery voltage. 0..6.13 N per motor gives 24.5 N in total, 2.5 times the 9.81 N weight.
motor_thrust_min_n: 0.0
motor_thrust_max_n: 6.13

# Yaw reaction torque per newton of thrust, m: the ratio of the propeller's drag torque to its thrust,
# measured on a torque-sensing thrust stand (or the propeller maker's Cq/Ct times its diameter).
yaw_torque_coefficient_m: 0.013

# First-order time constant of motor + ESC + propeller, s: from a step response on the thrust stand (time to
# reach 63 % of a commanded thrust step).
motor_time_constant_s: 0.03

# Radius of the sphere that contains the whole vehicle including propeller tips, m: arm length plus propeller
# radius, rounded up. This is r_q of the barrier function (paper: r_q = 0.2 m).
radius_m: 0.2

# Body rate limit used by the controller, rad/s: at most PX4's MC_ROLLRATE_MAX / MC_PITCHRATE_MAX (in deg/s) of
# the vehicle's parameter file; 6 rad/s keeps the rate loop out of saturation.
max_body_rate_rad_s: 6.0

# PX4 THR_MDL_FAC, in [0, 1]: the curvature of the ESC/propeller thrust curve (0: thrust linear in the command,
# 1: quadratic). Fit from the same thrust-stand data as the thrust range, or copy from the vehicle's PX4 params.
thrust_model_factor: 0.3

# Tilt limit used by the controller, rad (0.7 rad = 40 degrees): at most PX4's MPC_TILTMAX_AIR; it also caps
# the horizontal acceleration at g tan(0.7) = 8.3 m/s^2, well above the 2 m/s^2 the missions use.
max_tilt_rad: 0.7
