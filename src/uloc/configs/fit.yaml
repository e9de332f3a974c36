# python -m uloc fit [group=option ...] [key=value ...]
defaults:
  - _self_
  - paths: default
  - data: mcd
  - model: bilstm
  - trainer: default
  - callbacks: default
  - logger: mlflow
  - experiment: null

task_name: fit
seed: 0
# MLflow experiment the run goes to
experiment_name: uloc
# test the best checkpoint (lowest validation RMSE) after training
test_after_fit: true
# resume: path of a checkpoint to continue training from (e.g. <run dir>/checkpoints/last.ckpt)
ckpt_path: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${model.name}_${data.name}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    # a multirun (-m ... seed=0,1,2,3,4) ends with the seed average (aggregate.csv/.md in the
    # sweep directory, an MLflow parent run with the seeds as children)
    aggregate_seeds:
      _target_: uloc.evaluation.aggregate.AggregateSeeds
