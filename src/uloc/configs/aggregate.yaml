# python -m uloc aggregate [model_name=...] [data_name=...] [label_source=...] [tags=...] [ablation=...] [seeds=[0,1,2]]
# Reads FINISHED fit runs from the MLflow store (latest run per group and seed).
# python -m uloc aggregate files='results/2026-12-14/mcd_bilstm_2ep_seed*.json' [seeds=[...]]
# The same table from committed result files (paths or globs, or a list of them) instead of the store;
# merge='{<column>: [<group>, ...]}' puts groups (file names less _seed<n>) into one column.
defaults:
  - _self_

task_name: aggregate
experiment_name: uloc   # an MLflow experiment, or a list, e.g. [uloc-recipe-mcd-best,uloc-recipe-go]
tracking_uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlflow.db}
paths:
  output_dir: ${hydra:runtime.output_dir}
model_name: null   # filter: tag model
data_name: null   # filter: tag data
label_source: null
tags: null
ablation: null
seeds: null
files: null   # result files instead of the store (a path, a glob, or a list)
merge: null   # with files=: {<column>: [<group>, ...]}, one configuration's seeds recorded under several names

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
