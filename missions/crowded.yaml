# Ten quadrotors and ten static obstacles in the paper's simulation volume [-8, 8] x [-8, 8] x [0.5, 2] m
# (section V, "Simulations"; obstacle radii drawn from [0.1, 1] m). One fixed random-looking layout, drawn once
# with a fixed seed and written out here: starts (and goals) are at least d_s + 2 r_q + 0.5 m = 1.3 m apart,
# starts and goals at least r_o + r_q + d_so + 0.5 m from every obstacle, obstacles do not overlap, and every
# start is at least 6 m from its goal (the longest leg, 15.2 m, lasts 19 s at 1.5 m/s).
name: crowded
duration_s: 60
vehicle_file: ../vehicles/voxl2_quad.yaml
arena: {min_m: [-10, -10, 0], max_m: [10, 10, 3]}

controller:
  v_max_m_s: 1.5
  a_max_m_s2: 2.0
  # auto: 3.89 m between quadrotors, 2.46 m to obstacles (for the largest obstacle radius here, 0.8 m; the
  # paper's 2.63 m is for radii up to 1 m).
  detection_range_quad_m: auto
  detection_range_obstacle_m: auto

reference:
  legs: 1

vehicles:
  - {id: 0, start_m: [-0.65, -5.07, 1.30], goal_m: [1.66, 1.75, 0.77]}
  - {id: 1, start_m: [4.49, 3.23, 0.54], goal_m: [-3.60, -3.44, 0.95]}
  - {id: 2, start_m: [-4.11, 7.02, 1.06], goal_m: [1.15, -5.66, 0.84]}
  - {id: 3, start_m: [1.18, -0.52, 1.18], goal_m: [-4.30, 7.38, 1.52]}
  - {id: 4, start_m: [-7.08, -1.18, 1.60], goal_m: [1.51, 6.87, 1.61]}
  - {id: 5, start_m: [4.95, 6.48, 1.62], goal_m: [-4.24, 0.48, 1.08]}
  - {id: 6, start_m: [0.21, 6.19, 1.66], goal_m: [3.06, -5.63, 1.82]}
  - {id: 7, start_m: [3.13, 7.28, 1.34], goal_m: [-6.22, -4.71, 1.99]}
  - {id: 8, start_m: [5.84, -5.47, 1.41], goal_m: [4.16, 2.25, 1.59]}
  - {id: 9, start_m: [-3.65, 2.86, 1.82], goal_m: [7.02, 6.07, 0.85]}

obstacles:
  - {name: o0, position_m: [-0.63, 4.52, 1.44], radius_m: 0.80}
  - {name: o1, position_m: [-4.82, 2.27, 0.82], radius_m: 0.45}
  - {name: o2, position_m: [3.84, -4.20, 0.67], radius_m: 0.78}
  - {name: o3, position_m: [-7.62, 5.35, 1.43], radius_m: 0.67}
  - {name: o4, position_m: [4.74, -0.50, 1.37], radius_m: 0.34}
  - {name: o5, position_m: [-6.14, -2.66, 1.61], radius_m: 0.16}
  - {name: o6, position_m: [3.99, 4.57, 1.40], radius_m: 0.28}
  - {name: o7, position_m: [4.76, 1.99, 0.55], radius_m: 0.15}
  - {name: o8, position_m: [-2.35, -0.41, 1.31], radius_m: 0.71}
  - {name: o9, position_m: [5.24, -6.10, 0.56], radius_m: 0.25}
