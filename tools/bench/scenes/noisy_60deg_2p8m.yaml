# Issue #11 scene A: two cameras 60° apart at 2.8 m, 0.2 px dot noise.
robot: {driver: sim}
cameras:
  - {name: left, source: sim, distance: 2.8, azimuth: -30, elevation: 10, look_at: [0.9, 0.0, 0.8], fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.2}
  - {name: right, source: sim, distance: 2.8, azimuth: 30, elevation: 10, look_at: [0.9, 0.0, 0.8], fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.2}
