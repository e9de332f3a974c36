# python -m uloc cv recipe=<name> folds=loso seeds=[0,1,2] [launcher=joblib|basic|slurm]
# The recipe cross-validated by sequence (uloc.tasks.cv): each fold trains on the other sequences
# and scores the held-out ones; the recipe is frozen once (its hash checked in every fold), folds
# run through Hydra's launchers; a table per fold and seed, the mean over folds, one folder per
# seed for `record`, one MLflow parent run. The same command with the same hydra.run.dir resumes.
defaults:
  - _self_
  - paths: default
  - logger: mlflow
  - recipe: mcd_best

task_name: cv
# loso (one sequence held out per fold) | a number of folds (contiguous groups of the sequences)
folds: loso
seeds: [0]
# the sequences to fold over, in order; null: every sequence present in the recipe's data
sequences: null
# how the (fold, seed) runs are launched: joblib (in parallel on this machine), basic (one after
# the other), slurm (a job array; hydra.launcher.* of configs/hydra/launcher/slurm.yaml via
# launcher_overrides)
launcher: joblib
# joblib: the runs at once (null: one per core)
n_jobs: null
# more overrides of every fold's `run`, e.g. ['hydra.launcher.partition=cpu']
launcher_overrides: []
experiment_name: ${recipe.experiment_name}

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${recipe.name}
  job:
    chdir: false
