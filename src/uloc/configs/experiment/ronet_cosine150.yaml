# @package _global_
# The best RoNet recipe (docs/experiments.md, RoNet: 3.06 ± 0.09 cm over seeds 0-4): the paper's
# full schedule (paper_ronet: 150 epochs, Adam, batch 64, S = 20) with the learning rate on a
# cosine from 1e-3 to 1e-5 instead of halving it every 20 epochs. Five seeds, one after another,
# then their mean:
#   python -m uloc fit experiment=ronet_cosine150 seed=<s>        # s = 0..4
#   python -m uloc aggregate experiment_name=uloc-paper-ronet-cosine150 model_name=mamba \
#     data_name=ronet seeds=[0,1,2,3,4]
# (the same as experiment=ronet_cosine60 trainer.max_epochs=150
# experiment_name=uloc-paper-ronet-cosine150, the command the recorded runs were given)
defaults:
  - paper_ronet

callbacks:
  step_lr:
    schedule: cosine
experiment_name: uloc-paper-ronet-cosine150
