# python -m uloc robustness recipe=<name> [recipe.stages.learner.ckpt_path=<ckpt> | +reuse.learner=<folder>]
# The recipe on its test sequences under a grid of anchor and radio faults (uloc.tasks.robustness):
# a table and a plot of RMSE against each fault's severity, for the recipe and its learner alone.
defaults:
  - _self_
  - paths: default
  - logger: mlflow
  - recipe: mcd_best

task_name: robustness
seed: 0   # the recipe's seed and the faults' (dropout and NLOS draws)
grid:
  dead: all                 # every anchor dead for the whole sequence, in turn (all | [anchors] | [])
  bias: [-1.0, -0.5, 0.5, 1.0]   # metres added to every range of one anchor
  bias_anchors: all         # the anchors biased, in turn (all | [anchors])
  dropout: [0.1, 0.3, 0.5]  # each range lost with this probability
  nlos: [2.0]               # NLOS bursts per minute, 2 s each on one anchor, 2.5-5 m long
# more scenarios: [{name: <name>, faults: [<fault>, ...]}] (faults as for `perturb`)
scenarios: []
# per stage, a finished run folder whose learner to use instead of training one (+reuse.learner=...)
reuse: {}
# one fold of a cross-validation by sequence, as for run: the folds of `scheme` (loso | a number of
# folds) over `sequences`, this being fold `index` (null: the recipe's own split); every stage then
# trains on the fold's training sequences and the faults go into its held-out ones
fold:
  scheme: loso
  sequences: []
  index: null
experiment_name: ${recipe.experiment_name}

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${recipe.name}
  job:
    chdir: false
