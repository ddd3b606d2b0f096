# The side-by-side comparison as a campaign: the demo mission's short form flown four ways
# on the same seeds (common random numbers), in wind 0-8 m/s from any direction, light
# turbulence, one 1-cosine gust, and mass and rotor drag unknown to the controller.
#   nmpc          terrainflight's plan tracked by NMPC + EKF (OFFBOARD)
#   plan-mission  the same plan thinned to mission items, flown in AUTO.MISSION
#   qgc-3, qgc-10 QGroundControl's terrain-follow survey items (tolerance 3 m and 10 m, 30 m terrain)
#   terrainflight campaign examples/campaign_compare_strategies.yaml --out out/compare-campaign --workers 2
# The summary gives per-strategy collision and window-violation rates with Wilson intervals
# (docs/compare.md).
name: compare-strategies
seed: 2027
samples: 30
timeout_s: 600
missions: [demo-short]
factors:
  strategy: {grid: [nmpc, plan-mission, qgc-3, qgc-10]}
  wind_speed_mps: {uniform: [0, 8]}
  wind_direction_deg: {uniform: [0, 360]}
  turbulence: light
  gust_amplitude_mps: {uniform: [0, 6]}
  gust_direction_deg: {uniform: [0, 360]}
  gust_time_s: {uniform: [12, 40]}
  gust_duration_s: {uniform: [1, 4]}
  mass_scale: {uniform: [0.8, 1.2]}
  drag_scale: {uniform: [0.5, 2.0]}
