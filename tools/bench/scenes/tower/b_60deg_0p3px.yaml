# cell bench tasks, scene B: cameras 60° apart (off-centre: -20° and +40°), 0.3 px noise.
robot: {driver: sim}
cameras:
  - {name: cam1, distance: 2.7, azimuth: -20, elevation: 15, fov_deg: 30, noise_px: 0.3}
  - {name: cam2, distance: 3.2, azimuth: 40, elevation: 13, fov_deg: 28, noise_px: 0.3, resolution: [800, 600]}
objects:
  - {name: d1, kind: dice, color: orange, position: [0.95, 0.3, 0.42], yaw_deg: 10}
  - {name: d2, kind: dice, color: green, position: [1.12, -0.12, 0.42], yaw_deg: -20}
  - {name: d3, kind: dice, color: yellow, position: [0.92, -0.36, 0.42], yaw_deg: 35}
  - {name: pad, kind: place, position: [0.72, 0.08, 0.40], yaw_deg: 20}
