# best checkpoint by validation RMSE (monitor: auto = the data's val RMSE key)
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best-{epoch:03d}
  monitor: auto
  mode: min
  save_top_k: 1
  auto_insert_metric_name: false
# last.ckpt at the end of every epoch, to resume from (ModelCheckpoint's own save_last writes it
# only in the epochs that improve the best, since Lightning 2.6)
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  enable_version_counter: false
progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 20
epoch_timer:
  _target_: uloc.callbacks.EpochTimer
# the per-epoch learning-rate schedule. schedule=step (the paper's): lr (model.lr, 1e-3) times
# gamma every step_size epochs; schedule=cosine: from lr down to min_factor * lr at the last epoch
step_lr:
  _target_: uloc.callbacks.StepLR
  schedule: step
  step_size: 20
  gamma: 0.5
  min_factor: 0.01
