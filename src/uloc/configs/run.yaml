# python -m uloc run recipe=<name> [seed=<s>] [hydra.run.dir=<dir>]
# A recipe (configs/recipe/<name>.yaml) chains stages: a learner (fit, or test of a checkpoint), a
# geometric stage that takes an earlier stage's predictions as its prior, optional post-stages.
# Each stage runs in <run dir>/<stage>/ and is an MLflow child run of the recipe's parent run; the
# final stage's metrics.json and predictions.csv are copied to <run dir>/. A stage whose folder
# already holds a finished run (metrics.json and predictions.csv) is reused, not run again, so the
# same command with the same hydra.run.dir resumes a recipe; a learner stopped mid-training
# resumes from its checkpoints/last.ckpt.
defaults:
  - _self_
  - paths: default
  - logger: mlflow
  - recipe: mcd_best

task_name: run
seed: 0
# MLflow experiment of the parent run and its stages
experiment_name: ${recipe.experiment_name}
# per stage name, a finished run folder of that stage to reuse instead of running it, e.g.
# +reuse.learner=outputs/run/<time>_mcd_best_s0/learner
reuse: {}
# one fold of a cross-validation (set by `python -m uloc cv`, uloc.tasks.cv): the folds of
# `scheme` (loso | a number of folds) over `sequences`, this run being fold `index`; every stage
# then trains on the fold's training sequences and is scored on its held-out ones
fold:
  scheme: loso
  sequences: []
  index: null
# every stage's data folder (data.root; a tested checkpoint's data_root), e.g. a copy of the data
# with faults injected into the test files (robustness); null: each stage's own
data_root: null
# this run as one part of a cv or robustness run (set by them): tagged uloc.part_of=<kind>:<id>
# and uloc.part=<label>, a child of their MLflow run, left out of report's tables
within:
  kind: null
  id: null
  label: null
  run_id: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${recipe.name}_s${seed}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    # a multirun (-m recipe=mcd_best seed=0,1,2,3,4) ends with the seed average of its recipes
    aggregate_seeds:
      _target_: uloc.evaluation.aggregate.AggregateSeeds
