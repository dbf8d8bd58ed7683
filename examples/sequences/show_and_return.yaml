# A user's own sequence (tasks/sequence.py): list this folder in the config's
#   tasks: {dirs: [examples/sequences]}
# and run it with POST /jobs {"task": "show_and_return", "params": {"goal": "a"}}.
# `cell task check examples/sequences/show_and_return.yaml` prints the resolved steps.
name: show_and_return
summary: Teach where the robot stands, servo to the goal through a point above it, come back.
params:
  goal: {type: target, description: the taught target to visit}
  above: {type: affine, default: [0, -20, 0, 0, 0, 0, 0, -20, 0, 0, 0, 0],
          description: "a pose 20 px up in both cameras, passed on the way"}
  dwell_s: {type: number, default: 0.5, description: how long to stay at the goal (s)}
  label: {type: string, default: start}
steps:
  - {step: teach, name: "${label}_pose"}
  - step: move
    target: "${goal}"
    via: [{affine: "${above}", share: 0.6}]
    duration_s: 3.0
  - {step: wait, seconds: "${dwell_s}"}
  - {step: release}
  - {step: move, target: "${label}_pose", duration_s: 2.0}
