# Issue #11 scene B: two cameras 30° apart at 3.5 m, 0.3 px dot noise.
robot: {driver: sim}
cameras:
  - {name: left, source: sim, distance: 3.5, azimuth: -15, elevation: 10, look_at: [0.9, 0.0, 0.8], fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.3}
  - {name: right, source: sim, distance: 3.5, azimuth: 15, elevation: 10, look_at: [0.9, 0.0, 0.8], fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.3}
