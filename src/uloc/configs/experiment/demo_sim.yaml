# @package _global_
# A two-minute demo on simulated data: python -m uloc fit experiment=demo_sim
defaults:
  - override /data: sim
  - override /model: gru
trainer:
  max_epochs: 5
experiment_name: uloc-demo
