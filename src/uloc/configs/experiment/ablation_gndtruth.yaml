# @package _global_
# Ablation (a): train on the survey-grade ground truth (frame G) instead of the prior-map labels.
# The run is tagged ablation=gndtruth_labels in MLflow.
defaults:
  - paper_mcd
data:
  label_source: gndtruth
