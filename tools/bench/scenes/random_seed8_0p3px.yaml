# Issue #11 scene C: /work/shared/tools/random-scene --seed 8 --noise 0.3 (44° apart, 2.7-2.8 m)
robot: {driver: sim}
cameras:
  - {name: cam1, source: sim, position: [3.51, -0.36, 1.35], look_at: [0.9, 0.0, 0.8], fov_deg: 24.3, resolution: [640, 480], rate_hz: 30, noise_px: 0.3}
  - {name: cam2, source: sim, position: [3.15, 1.62, 1.29], look_at: [0.9, 0.0, 0.8], fov_deg: 28.4, resolution: [640, 480], rate_hz: 25, noise_px: 0.3}
control: {rate_hz: 50}
