# cell bench tasks, scene C: cameras 90° apart (±45°), 0.1 px noise; four dice on the table.
# With cameras 90° apart the marker must face between them: the taught die and each die's
# grasp (the tool turned by the die's yaw, modulo 90°, from the taught one) keep the
# marker within ~65° of both cameras. A die turned 40° (as d1 was) has no such grasp: the
# stand-in gives it none, and the job's turn at it would show the plate edge-on to a camera.
robot: {driver: sim}
cameras:
  - {name: cam1, distance: 2.6, azimuth: -45, elevation: 16, fov_deg: 32, noise_px: 0.1}
  - {name: cam2, distance: 2.9, azimuth: 45, elevation: 14, fov_deg: 30, noise_px: 0.1}
objects:
  - {name: d1, kind: dice, color: green, position: [1.08, 0.02, 0.42], yaw_deg: -20}
  - {name: d2, kind: dice, color: orange, position: [0.86, -0.3, 0.42], yaw_deg: 15}
  - {name: d3, kind: dice, color: yellow, position: [0.9, 0.32, 0.42], yaw_deg: -10}
  - {name: d4, kind: dice, color: red, position: [1.25, -0.3, 0.42], yaw_deg: 5}
  - {name: pad, kind: place, position: [0.7, 0.12, 0.40]}
