# Paper scenario 2/3, second test (Fig. 5): a 7 m high, 0.9 m wide wall, N = 200,
# h- = 2.5 m and no h+. With a large terrain-following weight k_TF the trajectory
# climbs the wall almost vertically to keep its height above ground.
#   terrainflight plan examples/wall_high_ktf.yaml --out out/wall_high
name: wall-high-ktf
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
  weights: {terrain: 100.0, time: 1.0, accel: 1.0, yaw: 1.0}
vehicle: friends-hexacopter
