# cell bench tasks, scene D: cameras 75° apart (-30° and +45°), 0.25 px noise, 3 m;
# four dice at other positions and yaws than the other scenes', the pad off the centre line.
robot: {driver: sim}
cameras:
  - {name: cam1, distance: 2.8, azimuth: -30, elevation: 15, fov_deg: 31, noise_px: 0.25}
  - {name: cam2, distance: 3.0, azimuth: 45, elevation: 17, fov_deg: 30, noise_px: 0.25}
objects:
  - {name: o1, kind: dice, color: orange, position: [1.05, 0.22, 0.42], yaw_deg: -15}
  - {name: g1, kind: dice, color: green, position: [0.9, -0.3, 0.42], yaw_deg: 25}
  - {name: y1, kind: dice, color: yellow, position: [1.2, -0.05, 0.42], yaw_deg: 5}
  - {name: r1, kind: dice, color: red, position: [0.86, 0.38, 0.42], yaw_deg: -35}
  - {name: pad, kind: place, position: [0.7, -0.1, 0.40], yaw_deg: -10}
