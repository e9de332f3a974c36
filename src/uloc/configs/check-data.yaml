# python -m uloc check-data data=mcd: range consistency, anchor ID swaps, label frames, coverage,
# visibility; report.md with figures in the run directory
defaults:
  - _self_
  - paths: default
  - data: mcd

task_name: check-data

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}_${data.name}
  job:
    chdir: false
