# best checkpoint by validation RMSE (monitor: auto = the data's val RMSE key) and `last`
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best-{epoch:03d}
  monitor: auto
  mode: min
  save_top_k: 1
  save_last: true
  auto_insert_metric_name: false
progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 20
epoch_timer:
  _target_: uloc.callbacks.EpochTimer
# the paper's schedule: lr (model.lr, 1e-3) halved every 20 epochs
step_lr:
  _target_: uloc.callbacks.StepLR
  step_size: 20
  gamma: 0.5
