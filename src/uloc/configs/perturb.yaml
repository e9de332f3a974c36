# python -m uloc perturb input=<packed CSV> out=<csv> 'faults=[{kind: dead, anchor: 3}]' [seed=0]
# Anchor and radio faults (uloc.data.faults): dead (anchor, start, end), bias (anchor, meters),
# scale (anchor, factor), dropout (rate[, anchor]), nlos (rate bursts/min, burst s, meters[, anchor]),
# swap (anchors: [a, b]); times in seconds from the first row. Deterministic given the seed.
defaults:
  - _self_
  - paths: default

task_name: perturb
seed: 0
input: ???
out: ???
faults: []

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
