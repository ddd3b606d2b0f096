# terrainflight demo mission on the bundled USGS Sagehen Creek crop (see README.md here).
# Made by scripts/make_demo_data.py; waypoints are cell centres of the source DEM.
name: sagehen-demo
terrain:
  dem: sagehen_demo_10m.tif
waypoints:
  crs: EPSG:4326            # lon, lat [deg]
  points:
    - [-120.2915900, 39.4464575]
    - [-120.2905076, 39.4456775]
    - [-120.2889044, 39.4461733]
altitude: {desired_m: 3.0, min_m: 2.5, max_m: 3.5}   # above terrain [m]
planner:
  waypoint_tolerance_m: 0.5
vehicle: friends-hexacopter
wind: {mean_mps: [4.0, 0.0, 0.0], turbulence: light, seed: 1}
