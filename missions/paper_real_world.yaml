# The paper's lab experiment (section V, "Real-world Experiments"): three quadrotors cross each other between
# three static obstacles of radius 0.15 m in a 10 x 6 x 4 m room, five back-and-forth motions (10 legs).
#
# Layout (the paper gives no coordinates; this is a faithful reconstruction, not a copy): the obstacles sit on
# a circle of radius 0.75 m around the room centre, 120 degrees apart (1.30 m from each other, so a vehicle can
# pass between two of them: 0.65 m from each centre > 0.55 m = d_so + r_q + r_o). Each vehicle flies 5.6 m
# along one of the triangle's three midlines, which pass between the obstacles 0.56 m from each centre: the
# straight lines are just clear of the obstacles and cross each other pairwise at the midpoints of the
# triangle's sides, within 0.65 m of one another near the centre. The three quadrotors fly at slightly
# different heights (1.35, 1.5, 1.65 m) so the scene is not exactly rotation-symmetric.
#
# Detection ranges as the paper printed them: 3.60 + 2 dt v_max = 3.9 m between quadrotors and
# 1.7 + dt v_max = 1.85 m to obstacles (`auto` would give 1.9986 m to these obstacles: see
# flightstack/bounds.py for the discrepancy).
#
# Controller: the default profile (the true relative velocity in the barrier, deadlock detection, a 5 cm barrier
# margin). With `profile: paper` (the paper's conservative v~ = -|v_rel| p_rel/|p_rel|, which counts sideways
# motion as approach) the barrier cannot be satisfied on this layout, where every leg passes an obstacle 0.56 m
# from its centre and crosses two teammates: `flightstack sim` completes 0 of 10 legs per vehicle with 64% of the
# control steps relaxed, against 10 of 10 legs with 1% relaxed for the exact barrier (seed 0). Both forms
# coincide head-on, so the detection-range bounds hold for either.
#
# Duration: each 5.6 m leg lasts T = max(1.875 * 5.6 / 1.5, sqrt(5.7735 * 5.6 / 2)) = max(7.0, 4.02) = 7.0 s;
# 10 legs + 9 hovers of 2 s + 10 s margin = 70 + 18 + 10 = 98 s, rounded up to 100 s.
name: paper_real_world
duration_s: 100
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-5, -3, 0], max_m: [5, 3, 4]}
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
  detection_range_quad_m: 3.9
  detection_range_obstacle_m: 1.85

reference:
  kind: minimum_jerk
  legs: 10
  hover_s: 2.0
  start_delay_s: 0

vehicles:
  - {id: 0, start_m: [-2.8, 0.188, 1.5], goal_m: [2.8, 0.188, 1.5]}
  - {id: 1, start_m: [1.238, -2.519, 1.35], goal_m: [-1.562, 2.331, 1.35]}
  - {id: 2, start_m: [1.562, 2.331, 1.65], goal_m: [-1.238, -2.519, 1.65]}

obstacles:
  - {name: o1, position_m: [0.0, 0.75, 1.5], radius_m: 0.15, motion: {kind: static}}
  - {name: o2, position_m: [-0.6495, -0.375, 1.5], radius_m: 0.15, motion: {kind: static}}
  - {name: o3, position_m: [0.6495, -0.375, 1.5], radius_m: 0.15, motion: {kind: static}}
