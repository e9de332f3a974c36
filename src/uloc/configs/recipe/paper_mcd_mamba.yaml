# @package recipe
# The paper's ULOC on MCD, learner only: its Mamba network under its protocol (150 epochs, Adam,
# batch 64, lr 1e-3 halved every 20 epochs, S = 20, slamprior labels, both tags).
#   python -m uloc run recipe=paper_mcd_mamba seed=0
name: paper_mcd_mamba
experiment_name: uloc-recipe-paper-mcd-mamba
stages:
  learner:
    task: fit
    ckpt_path: null                 # a trained checkpoint: test it instead of fitting
    overrides:
      - experiment=paper_mcd
      - model=mamba
    extra: []
final: learner
# printed beside the result (per test sequence, metres)
reference:
  paper ULOC: {ntu_day_02: 1.59, ntu_day_10: 2.90, ntu_night_04: 2.02, ntu_night_13: 1.75}
