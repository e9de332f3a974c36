# @package _global_
# Ablation (b): one tag (10 inputs, 3 outputs) instead of two. Tagged ablation=one_tag in MLflow.
defaults:
  - paper_mcd
data:
  tags: tag0
