# RNN-family baseline: cell gru, bidirectional false (see uloc.models.rnn)
_target_: uloc.models.module.UWBLocalizer
name: gru
net:
  _target_: uloc.models.rnn.RNNLocalizer
  cell: gru
  bidirectional: false
  embed_dim: 128
  hidden: [256, 128, 64]
lr: 1.0e-3
weight_decay: 0.0
compile: false            # true: torch.compile the network (eager fallback with a warning)
head: point               # point | gaussian (mean + per-axis variance, Gaussian NLL; see README)
warmup_epochs: 1          # gaussian: epochs of MSE on the mean before the NLL
# training-only augmentation of the range inputs (uloc.models.augment; 0 = off): per heard range,
# drop probability, Gaussian noise std (m), NLOS probability and maximum positive bias (m); per
# window and anchor: probability of a dead anchor, of a constant bias, and that bias's maximum (m)
augment:
  range_dropout: 0.0
  range_noise: 0.0
  nlos_prob: 0.0
  nlos_bias: 0.0
  anchor_dead: 0.0
  anchor_bias: 0.0
  anchor_bias_max: 0.0
