# Plan on an SRTM-like copy of a 1 m lidar DTM (30 m cells, a random vertical bias and tilt),
# fly over the lidar itself, and see how much terrain.uncertainty_m it takes to stop the
# collisions. The grid on uncertainty_m crosses every value with the same draws of DEM
# error and wind (common random numbers), so the rows of the summary compare like with like.
#   terrainflight campaign examples/campaign_dem_truth.yaml --out out/dem-truth --workers 2
name: dem-truth
seed: 7
samples: 10
timeout_s: 600
missions:
  - file: campaign_lidar_mission.yaml
factors:
  plan_resolution_m: 30
  plan_bias_m: {normal: [0.0, 2.0]}
  plan_slope_deg: {normal: [0.0, 1.0]}
  plan_slope_direction_deg: {uniform: [0, 360]}
  uncertainty_m: {grid: [0, 1, 2, 3, 4, auto]}
  wind_speed_mps: {uniform: [0, 4]}
  wind_direction_deg: {uniform: [0, 360]}
