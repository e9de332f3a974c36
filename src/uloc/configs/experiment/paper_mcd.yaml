# @package _global_
# The paper's protocol on MCD: 150 epochs, Adam (batch 64, lr 1e-3 halved every 20 epochs), S = 20,
# min_anchors 1, slamprior labels, both tags. Five seeds and their average:
#   python -m uloc fit -m experiment=paper_mcd model=mamba seed=0,1,2,3,4
defaults:
  - override /data: mcd
  - override /model: mamba
trainer:
  max_epochs: 150
data:
  seq_len: 20
  min_anchors: 1
  batch_size: 64
model:
  lr: 1.0e-3
callbacks:
  step_lr:
    step_size: 20
    gamma: 0.5
experiment_name: uloc-paper-mcd
