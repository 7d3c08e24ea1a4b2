# The bundled demo of `flightstack fly`: three quadrotors fly back and forth on three lanes 1.8 m apart in a
# 8 x 6 x 3 m mocap room, the middle one against the others, past two static obstacles that sit between the
# lanes (0.9 m from each, 0.35 m more than the 0.55 m the barrier keeps). Each lane is 4 m, flown 4 times
# (2 back-and-forth motions) at a peak speed of 0.6 m/s, slow enough that neighbours passing each other stay
# inside the feasible set of the paper's conservative barrier too (`controller.profile: paper`; see
# docs/reproduction.md for what happens at 1.5 m/s).
#
# Detection ranges: `auto`, the non-conservative discrete bounds of Propositions 1 and 2 for these speeds.
# Duration: each 4 m leg lasts max(1.875 * 4 / 0.6, sqrt(5.7735 * 4 / 2)) = 12.5 s; 4 legs + 3 hovers of 2 s
# + margin = 56 + 34 s.
name: lab_demo
duration_s: 90
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-4, -3, 0], max_m: [4, 3, 3]}
goal_tolerance_m: 0.3
plant_dt_s: 0.001

controller:
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  kind: minimum_jerk
  legs: 4
  hover_s: 2.0
  peak_speed_m_s: 0.6

vehicles:
  - {id: 0, start_m: [-2.0, -1.8, 1.2], goal_m: [2.0, -1.8, 1.2]}
  - {id: 1, start_m: [2.0, 0.0, 1.4], goal_m: [-2.0, 0.0, 1.4]}
  - {id: 2, start_m: [-2.0, 1.8, 1.6], goal_m: [2.0, 1.8, 1.6]}

obstacles:
  - {name: o1, position_m: [-1.0, -0.9, 1.3], radius_m: 0.15, motion: {kind: static}}
  - {name: o2, position_m: [1.0, 0.9, 1.5], radius_m: 0.15, motion: {kind: static}}
