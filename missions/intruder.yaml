# One quadrotor flies 8 m along x while a non-reacting spherical intruder (radius 0.2 m) crosses its path at right
# angles at 1.0 m/s (+y). Timing: the 8 m minimum-jerk leg at 1.5 m/s and 2 m/s^2 lasts
# T = max(1.875 * 8 / 1.5, sqrt(5.7735 * 8 / 2)) = max(10.0, 4.81) = 10 s and passes x = 0 at T / 2 = 5 s, so the
# intruder starts at y = -1.0 m/s * 5 s = -5 m and would reach (0, 0, 1.5) at that same instant.
name: intruder
duration_s: 20
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-6, -6, 0], max_m: [6, 6, 4]}

controller:
  v_max_m_s: 1.5
  a_max_m_s2: 2.0
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  legs: 1
  start_delay_s: 0
  peak_speed_m_s: 1.5

vehicles:
  - {id: 0, start_m: [-4.0, 0.0, 1.5], goal_m: [4.0, 0.0, 1.5]}

obstacles:
  - name: intruder
    position_m: [0.0, -5.0, 1.5]
    radius_m: 0.2
    motion: {kind: constant_velocity, velocity_m_s: [0.0, 1.0, 0.0]}
