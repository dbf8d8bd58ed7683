# /work/shared/tools/random-scene --seed 40 --noise 0.3 (57° apart, 2.55-2.69 m)
robot: {driver: sim}
cameras:
  - {name: cam1, source: sim, position: [3.33, -0.76, 0.80], look_at: [0.9, 0.0, 0.8], fov_deg: 36.4, resolution: [800, 600], rate_hz: 20, noise_px: 0.3}
  - {name: cam2, source: sim, position: [2.96, 1.73, 0.88], look_at: [0.9, 0.0, 0.8], fov_deg: 34.4, resolution: [640, 480], rate_hz: 20, noise_px: 0.3}
control: {rate_hz: 100}
