# the default callbacks plus an exponential moving average of the weights (uloc.callbacks.EMA):
# validation (so the best checkpoint), the checkpoints' weights and the test use the average,
# average = decay * average + (1 - decay) * weights after each optimizer step from start_step on
#   python -m uloc fit callbacks=ema [callbacks.ema.decay=0.999]
defaults:
  - default
  - _self_
ema:
  _target_: uloc.callbacks.EMA
  decay: 0.999          # ~1 / (1 - decay) = 1,000 steps of memory (RoNet: ~2 epochs at batch 64)
  every_n_steps: 1
  start_step: 0
