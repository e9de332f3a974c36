# python -m uloc breakdown predictions=<run>/predictions.csv [sequence=<name>] [seconds=20]
# RMSE per time segment of each sequence and its share of the squared error (see uloc.tasks.breakdown).
defaults:
  - _self_

task_name: breakdown
predictions: ???
sequence: null   # one sequence; null: all in the file
seconds: 20      # segment length
paths:
  output_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
