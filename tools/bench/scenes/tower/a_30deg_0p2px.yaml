# cell bench tasks, scene A: cameras 30° apart (15° above the marker, 2.8 m), 0.2 px noise;
# dice at other positions and yaws than the default scene's, the pad elsewhere.
robot: {driver: sim}
cameras:
  - {name: cam1, distance: 2.8, azimuth: -15, elevation: 14, fov_deg: 30, noise_px: 0.2}
  - {name: cam2, distance: 3.0, azimuth: 15, elevation: 16, fov_deg: 30, noise_px: 0.2}
objects:
  - {name: r1, kind: dice, color: red, position: [1.0, -0.25, 0.42], yaw_deg: 15}
  - {name: g1, kind: dice, color: green, position: [1.15, 0.2, 0.42], yaw_deg: -30}
  - {name: y1, kind: dice, color: yellow, position: [0.88, 0.36, 0.42], yaw_deg: 40}
  - {name: pad, kind: place, position: [0.74, -0.06, 0.40]}
