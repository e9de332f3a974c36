# MLflow, embedded and file-backed: ./mlflow.db (SQLite) with artifacts in ./mlartifacts, shared
# by all runs started in this working directory. MLFLOW_TRACKING_URI overrides the store.
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: ${experiment_name}
  run_name: ${task_name}-${oc.select:model.name,ckpt}-${oc.select:data.name,ckpt}-s${seed}
  tracking_uri: ${oc.env:MLFLOW_TRACKING_URI,sqlite:///mlflow.db}
  artifact_location: null   # default store: ./mlartifacts
  log_model: false
