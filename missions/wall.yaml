# A deadlock on purpose: one quadrotor flies 6 m along x straight at a wall of nine spheres (radius 1 m) that spans
# y = -2.5 .. 2.5 m and the whole height of the arena (z = -0.5 .. 4.5 m against a 0 .. 4 m arena). The only way
# to the goal is around the side of the wall, 3.5 m off the straight line. With `controller.deadlock: off` the
# barrier stops the vehicle in front of the wall and it stays there; with `detect` (the default) it finds itself stuck and
# side-steps to its right until the wall is behind it.
name: wall
duration_s: 30
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-6, -6, 0], max_m: [6, 6, 4]}

controller:
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  legs: 1
  start_delay_s: 0
  peak_speed_m_s: 1.5

vehicles:
  - {id: 0, start_m: [-3.0, 0.0, 2.0], goal_m: [3.0, 0.0, 2.0]}

obstacles:
  - {name: w1, position_m: [0.0, -1.5, 0.5], radius_m: 1.0, motion: {kind: static}}
  - {name: w2, position_m: [0.0, 0.0, 0.5], radius_m: 1.0, motion: {kind: static}}
  - {name: w3, position_m: [0.0, 1.5, 0.5], radius_m: 1.0, motion: {kind: static}}
  - {name: w4, position_m: [0.0, -1.5, 2.0], radius_m: 1.0, motion: {kind: static}}
  - {name: w5, position_m: [0.0, 0.0, 2.0], radius_m: 1.0, motion: {kind: static}}
  - {name: w6, position_m: [0.0, 1.5, 2.0], radius_m: 1.0, motion: {kind: static}}
  - {name: w7, position_m: [0.0, -1.5, 3.5], radius_m: 1.0, motion: {kind: static}}
  - {name: w8, position_m: [0.0, 0.0, 3.5], radius_m: 1.0, motion: {kind: static}}
  - {name: w9, position_m: [0.0, 1.5, 3.5], radius_m: 1.0, motion: {kind: static}}
