# Paper scenario 2/3, first test (Fig. 4): a 7 m high, 0.9 m wide wall, N = 200,
# h- = 2.5 m and no h+. With a small terrain-following weight k_TF the time cost
# wins and the trajectory crosses the wall in an arc.
#   terrainflight plan examples/wall_low_ktf.yaml --out out/wall_low
name: wall-low-ktf
terrain:
  synthetic: {kind: wall, size_m: [36.0, 12.0], resolution_m: 0.15, height_m: 7.0, width_m: 0.9}
  footprint: {enabled: false}   # the paper's point vehicle
waypoints:
  crs: local
  points: [[-15.0, 0.0], [15.0, 0.0]]
altitude: {desired_m: 3.0, min_m: 2.5, max_m: null}
planner:
  nodes_per_segment: 200
  waypoint_tolerance_m: 0.5
  weights: {terrain: 0.05, time: 1.0, accel: 1.0, yaw: 1.0}
vehicle: friends-hexacopter
