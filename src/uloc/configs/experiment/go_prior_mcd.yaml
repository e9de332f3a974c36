# @package _global_
# The learner of the best MCD recipe: hybrid_mcd (Mamba, Gaussian head, 20 epochs) with the cosine
# schedule. The whole recipe, learner and GO with it as the learned prior, every option in one
# file, is configs/recipe/mcd_best.yaml: python -m uloc run recipe=mcd_best seed=0
defaults:
  - hybrid_mcd

callbacks:
  step_lr:
    schedule: cosine
