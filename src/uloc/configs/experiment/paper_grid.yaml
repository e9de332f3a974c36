# @package _global_
# The paper's ablation grid as one sweep: models x label source x tags x 5 seeds (40 runs of the
# paper's protocol; see README "Running at scale"). Each group's seed average is written at the
# end (aggregate.md in the sweep directory, MLflow parent runs):
#   python -m uloc fit experiment=paper_grid
defaults:
  - paper_mcd
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: mamba,bilstm
      data.label_source: slamprior,gndtruth
      data.tags: both,tag0
      seed: 0,1,2,3,4
