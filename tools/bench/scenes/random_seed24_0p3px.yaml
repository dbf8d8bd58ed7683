# /work/shared/tools/random-scene --seed 24 --noise 0.3 (69° apart, 2.64-2.77 m)
robot: {driver: sim}
cameras:
  - {name: cam1, source: sim, position: [3.24, -1.15, 1.75], look_at: [0.9, 0.0, 0.8], fov_deg: 25.3, resolution: [800, 600], rate_hz: 30, noise_px: 0.3}
  - {name: cam2, source: sim, position: [2.67, 1.86, 1.40], look_at: [0.9, 0.0, 0.8], fov_deg: 25.4, resolution: [800, 600], rate_hz: 25, noise_px: 0.3}
control: {rate_hz: 100}
