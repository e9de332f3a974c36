# python -m uloc report [model_name=...] [data_name=...] [label_source=...] [tags=...] [ablation=...] [seeds=[0,1,2]]
# Reads FINISHED fit runs from the MLflow store (latest run per group and seed).
defaults:
  - _self_

task_name: report
experiment_name: uloc   # an MLflow experiment, or a list, e.g. [uloc-recipe-mcd-best,uloc-recipe-go]
tracking_uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlflow.db}
paths:
  output_dir: ${hydra:runtime.output_dir}
model_name: null   # filter: tag model
data_name: mcd   # filter: tag data
label_source: null
tags: null
ablation: null
seeds: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
