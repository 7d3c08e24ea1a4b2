# A short mission of the fault scenarios (`flightstack faults`, docs/reliability.md): two quadrotors fly against
# each other on lanes 1.2 m apart and 0.1 m apart in height (0.4 m more than the 0.8 m the barrier keeps between
# them), there and back, at a peak speed of 0.6 m/s in the 8 x 6 x 3 m room of missions/lab_demo.yaml. As they pass,
# each one's barrier to the other is active, so what the neighbour channel delivers matters.
#
# Duration: each 3 m leg lasts 1.875 * 3 / 0.6 = 9.4 s; 2 legs + 1 hover of 1 s = 19.8 s, limit 40 s.
name: faults_close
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
  - {id: 0, start_m: [-1.5, -0.6, 1.3], goal_m: [1.5, -0.6, 1.3]}
  - {id: 1, start_m: [1.5, 0.6, 1.4], goal_m: [-1.5, 0.6, 1.4]}
