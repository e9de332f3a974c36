# @package recipe
# The no-data demo as a recipe: a GRU learner trained on simulated data for a few minutes, then
# range-only graph optimization on the simulated site with that learner as its prior.
#   python -m uloc run recipe=demo_sim
name: demo_sim
experiment_name: uloc-demo
stages:
  learner:
    task: fit
    ckpt_path: null                 # a trained checkpoint: test it instead of fitting
    overrides:
      - experiment=demo_sim
      - data.root={run_dir}/sim_data    # one simulated data set for both stages
    extra: []
  geometry:
    task: baseline
    inputs:
      learned: learner
    overrides:
      - data=sim
      - data.root={run_dir}/sim_data
      - method=go
    extra: []
final: geometry
