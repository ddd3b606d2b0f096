# A short terrain-following leg over the Slovenian 1 m lidar DTM (ARSO LiDAR tile TM1 564/146,
# see ../shared/data/dem/SOURCES.md), the ground truth of examples/campaign_dem_truth.yaml.
#   terrainflight fly examples/campaign_lidar_mission.yaml --out out/lidar
name: slovenia-lidar-leg
terrain:
  dem: ../../shared/data/dem/slovenia_tm1_564_146_lidar_1m.tif
  crop_margin_m: 75        # room for a 30 m planning copy (at least 4 x 4 nodes)
waypoints:
  crs: local                 # metres east/north of the DEM centre
  points: [[-20.0, -10.0], [10.0, 5.0]]
altitude: {desired_m: 3.0, min_m: 2.5, max_m: 3.5}
vehicle: friends-hexacopter
wind: {mean_mps: [3.0, 0.0, 0.0], turbulence: light, seed: 1}
