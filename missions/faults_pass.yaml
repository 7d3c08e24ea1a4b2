# A short mission of the fault scenarios (`flightstack faults`, docs/reliability.md): two quadrotors fly against
# each other on lanes 1.8 m apart (as in missions/lab_demo.yaml) and 0.1 m apart in height, there and back, at a
# peak speed of 0.6 m/s in the 8 x 6 x 3 m room of lab_demo. Each keeps the other in its constraints all the way.
# The lanes are far enough apart that a vehicle which fails and lands as they pass (its last known position then
# held as a hazard by the other) leaves the other's goal and landing spot outside the barrier;
# missions/faults_close.yaml is the close variant.
#
# Duration: each 3 m leg lasts 1.875 * 3 / 0.6 = 9.4 s; 2 legs + 1 hover of 1 s = 19.8 s, limit 40 s.
name: faults_pass
duration_s: 40
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-4, -3, 0], max_m: [4, 3, 3]}
goal_tolerance_m: 0.3
plant_dt_s: 0.001

controller:
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  kind: minimum_jerk
  legs: 2
  hover_s: 1.0
  peak_speed_m_s: 0.6

vehicles:
  - {id: 0, start_m: [-1.5, -0.9, 1.3], goal_m: [1.5, -0.9, 1.3]}
  - {id: 1, start_m: [1.5, 0.9, 1.4], goal_m: [-1.5, 0.9, 1.4]}
