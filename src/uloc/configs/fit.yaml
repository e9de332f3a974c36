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
