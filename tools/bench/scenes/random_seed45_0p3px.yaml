# /work/shared/tools/random-scene --seed 45 --noise 0.3 (47° apart, 2.62-2.93 m)
robot: {driver: sim}
cameras:
  - {name: cam1, source: sim, position: [3.30, -1.05, 0.87], look_at: [0.9, 0.0, 0.8], fov_deg: 24.5, resolution: [640, 480], rate_hz: 20, noise_px: 0.3}
  - {name: cam2, source: sim, position: [3.59, 1.13, 0.56], look_at: [0.9, 0.0, 0.8], fov_deg: 26.1, resolution: [800, 600], rate_hz: 30, noise_px: 0.3}
control: {rate_hz: 40}
