# A lawnmower survey of a 300 m x 300 m box over the Sagehen Creek DEM (issue 14's test survey):
# 21 lines 15 m apart, 42 waypoints, 6.6 km. The DEM lies beside the repository (../shared/data/dem).
name: sagehen-survey
terrain:
  dem: ../../shared/data/dem/sagehen_creek_ca_10m.tif
survey:
  crs: EPSG:26911
  polygon:
    - [217500.0, 4369500.0]
    - [217800.0, 4369500.0]
    - [217800.0, 4369800.0]
    - [217500.0, 4369800.0]
  spacing_m: 15.0
  heading_deg: 90
  start: south-west
altitude: {desired_m: 3.0, min_m: 2.5, max_m: 3.5}
planner:
  nodes_per_segment: auto
wind:
  mean_mps: [4.0, 0.0, 0.0]  # 4 m/s from the west
vehicle: friends-hexacopter
