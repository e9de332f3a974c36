# @package _global_
# The paper's protocol with the Mamba model, a Gaussian head and a 20-epoch schedule: the learner
# of the best MCD recipe without its cosine schedule (go_prior_mcd adds it; the recipe itself is
# configs/recipe/mcd_best.yaml).
defaults:
  - paper_mcd
  - override /model: mamba

model:
  head: gaussian
trainer:
  max_epochs: 20
