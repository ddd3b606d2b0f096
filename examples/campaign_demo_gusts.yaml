# 200 seeded flights of the demo mission's short form (the first 30 m over the bundled
# Sagehen Creek DEM) in wind 0-8 m/s from any direction, light turbulence, one 1-cosine
# gust of up to 8 m/s during the follow phase, mass +-20 % and attitude-loop tau +-30 %
# unknown to the controller.
#   terrainflight campaign examples/campaign_demo_gusts.yaml --out out/demo-gusts --workers 2
# The outcome and the time it took are in docs/campaign.md.
name: demo-gusts
seed: 2026
samples: 200
timeout_s: 600
missions: [demo-short]
factors:
  wind_speed_mps: {uniform: [0, 8]}
  wind_direction_deg: {uniform: [0, 360]}
  turbulence: light
  gust_amplitude_mps: {uniform: [0, 8]}
  gust_direction_deg: {uniform: [0, 360]}
  gust_time_s: {uniform: [12, 40]}      # simulation time; the follow phase runs from about 10 s to 45 s
  gust_duration_s: {uniform: [1, 4]}
  mass_scale: {uniform: [0.8, 1.2]}
  tau_scale: {uniform: [0.7, 1.3]}
