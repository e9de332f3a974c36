# python -m uloc smooth ckpt_path=<file.ckpt> [ratio=<1/s³>] [data=... data.key=...]
# A checkpoint's window estimates through a causal constant-velocity Kalman filter, its ratio
# q/r chosen on the validation split (never on the test sequences), then scored on the test
# sequences like fit (a run tagged model=<model>+cv). Without data=..., the data config stored in
# the checkpoint (its root re-resolved from ULOC_DATA_DIR), with the scaler stored in it.
defaults:
  - _self_
  - paths: default
  - data: null
  - logger: mlflow

task_name: smooth
# null: the checkpoint's run's seed and MLflow experiment
seed: null
experiment_name: null
ckpt_path: ???
# the filter's q/r in 1/s³ (acceleration noise density over the estimates' variance; larger
# follows the estimates more closely); null: the best of 1e-2..1e6 on the validation split
ratio: null
# s: the filter restarts where successive windows of a sequence are farther apart than this
gap: 1.0
batch_size: 512

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
