# python -m uloc fuse learned=<fit run>/predictions.csv geometry=<baseline run>/predictions.csv [data=mcd]
# Per test window: the geometric estimate where it lies off the training map and enough anchors
# are heard (or, with a Gaussian head, where the learner's sigma is above sigma_max), else the
# learner's. Only run-time knowledge decides (the training positions are the map).
defaults:
  - _self_
  - paths: default
  - data: mcd
  - logger: mlflow

task_name: fuse
# the seed of the learned run (a tag, so that report averages fused runs over seeds)
seed: 0
experiment_name: uloc
learned: ???
geometry: ???
# names for the run's model tag (default: from each run's .hydra/config.yaml)
learned_name: null
geometry_name: null
# Defaults chosen on a spatial hold-out of the training data (docs/experiments.md, "Idea 3"):
# radius 0 = the geometry wherever it is well posed.
# m from the nearest training position beyond which the geometry is taken (null: data.coverage_radius)
radius: 0.0
# ... and only where the geometry is well posed: in >= min_heard_frac of the window's rows some
# tag hears >= heard_anchors anchors (0: any window)
heard_anchors: 3
min_heard_frac: 0.5
# m; null: ignore the learner's sigma
sigma_max: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${data.name}
  job:
    chdir: false
