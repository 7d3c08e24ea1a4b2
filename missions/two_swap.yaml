# Two quadrotors swap sides head-on at 1.5 m/s: the worst case of the paper's detection-range analysis
# (section IV-C, Fig. "rd_analysis"). They fly 6 m along x at z = 1.5 m with a 0.1 m lateral offset, so that the
# symmetric head-on deadlock is broken and the barrier has to steer them around each other.
name: two_swap
duration_s: 30
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-5, -5, 0], max_m: [5, 5, 4]}
goal_tolerance_m: 0.3
plant_dt_s: 0.001

controller:
  horizon_s: 1.0
  dt_s: 0.1
  rate_hz: 100
  alpha1: 36
  alpha2: 22
  safety_distance_quad_m: 0.4
  safety_distance_obstacle_m: 0.2
  v_max_m_s: 1.5
  a_max_m_s2: 2.0
  # auto: the paper's non-conservative discrete bound for these gains and limits (3.89 m between quadrotors).
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  kind: minimum_jerk
  legs: 1
  hover_s: 2.0
  start_delay_s: 0
  peak_speed_m_s: 1.5        # 6 m leg: T = 1.875 * 6 / 1.5 = 7.5 s

vehicles:
  - {id: 0, start_m: [-3.0, 0.05, 1.5], goal_m: [3.0, 0.05, 1.5]}
  - {id: 1, start_m: [3.0, -0.05, 1.5], goal_m: [-3.0, -0.05, 1.5]}

obstacles: []
