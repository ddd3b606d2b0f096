# Paper scenario 1 (Sec. 5.1, Fig. 3): terrain following through three waypoints
# on a real USGS NED 1/3" DEM (Eno River, North Carolina), sigma_w = 0.5 m,
# N = 80 nodes per segment, height window 2.5 .. 3.5 m above the terrain.
#   terrainflight plan examples/scenario1_ned.yaml --out out/scenario1
name: scenario1-ned
terrain:
  dem: ../../shared/data/dem/eno_river_nc_ned13.tif
  crop_margin_m: 40.0
waypoints:
  crs: EPSG:4326
  points:
    - [-79.1116, 36.1711]   # start
    - [-79.1111, 36.1714]
    - [-79.1105, 36.1712]
    - [-79.1101, 36.1717]
altitude: {desired_m: 3.0, min_m: 2.5, max_m: 3.5}
planner:
  nodes_per_segment: 80
  waypoint_tolerance_m: 0.5
  weights: {terrain: 10.0, time: 1.0, accel: 1.0, yaw: 1.0}
  solver: ipopt
vehicle: friends-hexacopter
