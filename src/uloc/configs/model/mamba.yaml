# ULOC's Mamba network (uloc.models.mamba.MambaLocalizer), ~0.47 M parameters at these sizes
_target_: uloc.models.module.UWBLocalizer
name: mamba
net:
  _target_: uloc.models.mamba.MambaLocalizer
  d_model: 128
  n_layers: 4
  d_state: 16
  expand: 2
  d_conv: 4
  dt_rank: auto           # ceil(d_model / 16)
  seq_len: ${data.seq_len}
  pos_embedding: learned  # learned (the paper) | none (exact streaming at any length)
  # kernel: the C++ CPU kernel (built on first use, ~10 s, cached; pure PyTorch on GPUs and where
  # it cannot be built) | fast: pure PyTorch, hand-written backward | compiled: fast's loops
  # torch.compiled on their own | ref: plain loop, autograd
  scan: kernel
lr: 1.0e-3
weight_decay: 0.0         # A_log and D never get weight decay
# torch.compile the network (inductor fuses the scan loops into C++ kernels on CPU, Triton on
# CUDA); falls back to eager with a warning where compiling is impossible. The first steps of a
# run and of each new batch shape pay the compile time (~1 min on 2 CPU cores).
compile: true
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
