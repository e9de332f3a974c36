# @package _global_
# RoNet's recipe before ronet_cosine150 (docs/experiments.md, RoNet: 3.12 ± 0.06 cm over seeds
# 0-4, at 40 % of the cost): the paper's protocol (paper_ronet) over 60 of its 150 epochs, with
# the learning rate on a cosine from 1e-3 to 1e-5 instead of halving it every 20 epochs. Five
# seeds, one after another, then their mean:
#   python -m uloc fit experiment=ronet_cosine60 seed=<s>        # s = 0..4
#   python -m uloc aggregate experiment_name=uloc-paper-ronet-cosine60 model_name=mamba \
#     data_name=ronet seeds=[0,1,2,3,4]
# (the same as experiment=paper_ronet trainer.max_epochs=60 callbacks.step_lr.schedule=cosine
# experiment_name=uloc-paper-ronet-cosine60, the command the recorded runs were given)
defaults:
  - paper_ronet

trainer:
  max_epochs: 60
callbacks:
  step_lr:
    schedule: cosine
experiment_name: uloc-paper-ronet-cosine60
