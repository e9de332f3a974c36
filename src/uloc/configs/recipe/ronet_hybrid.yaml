# @package recipe
# RoNet's learner and geometry together, without the anchors' positions: the paper's Mamba on
# RoNet (experiment=ronet_cosine60: the paper's protocol at 60 epochs, lr on a cosine), then
# recipe=ronet_go's GO (anchors self-calibrated from the training labels, on GTSAM) with the
# learner's estimate as a prior at every row: RoNet's tag always hears its eight anchors, so the
# prior is not kept for the rows with few anchors as on MCD. The prior's sigma was chosen on the
# validation file val/02-32 (its checkpoint-selection file, the learner's predictions there from
# `test ckpt_path=... data.test=[val/02-32] data.val=[]`) before the recipe ran on the test
# files: learner 3.19, GO 3.41, this 2.46 cm there (docs/experiments.md, 2026-12-24).
#   python -m uloc run recipe=ronet_hybrid seed=0
#   python -m uloc run recipe=ronet_hybrid seed=0 +reuse.learner=<a fit experiment=ronet_cosine60 run>
name: ronet_hybrid
experiment_name: uloc-recipe-ronet-hybrid
stages:
  learner:
    task: fit
    ckpt_path: null                 # a trained checkpoint: test it instead of fitting
    overrides:
      - experiment=ronet_cosine60   # RoNet, S = 20, Adam lr 1e-3 on a cosine to 1e-5, batch 64, 60 epochs
    extra: []                       # appended to overrides, e.g. extra='["trainer.max_epochs=2"]'
  geometry:
    task: baseline
    inputs:
      learned: learner              # learned=<the learner stage's predictions.csv>
    overrides:
      - data=ronet
      - method=go
      - anchors=calibrated          # RoNet publishes no anchor positions
      - calibration.f_scale=0.05    # recipe=ronet_go's GO, each value chosen on val/02-32
      - go.backend=gtsam
      - go.sigma_range=0.07
      - go.loss=cauchy
      - go.f_scale=0.5
      - go.sigma_acc=0.1
      - go.learned_max_anchors=null # the learned prior at every row
      - go.sigma_learned=0.05       # m (on val/02-32: 0.02 2.51, 0.03 2.47, 0.05 2.46, 0.08 2.61 cm)
    extra: []
final: geometry
# printed beside the result (centimetres, over both test files)
reference:
  paper ULOC: {overall: 3.06}
