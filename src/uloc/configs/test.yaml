# python -m uloc test ckpt_path=<file.ckpt> [data=... data.key=...]
# Without data=..., the data config stored in the checkpoint is used (its root re-resolved from
# ULOC_DATA_DIR), with the scaler stored in the checkpoint.
defaults:
  - _self_
  - paths: default
  - data: null
  - trainer: default
  - logger: mlflow

task_name: test
seed: 0
experiment_name: uloc
ckpt_path: ???
# with the checkpoint's stored data config: read the data from this folder instead (null: its own,
# re-resolved against ULOC_DATA_DIR)
data_root: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
