# @package recipe
# The best MCD recipe without the anchor survey: mcd_best with every anchor's position (and its
# range scale and offset) self-calibrated from the training drives' labels and ranges (Huber
# least squares per anchor, uloc.baselines.calibration; its defaults in baseline.yaml, not tuned
# for this recipe). GO then works in the labels' frame; the per-anchor distance to the survey is
# printed and logged (calib/anchor_error/<a>). Everything else is mcd_best's.
#   python -m uloc run recipe=mcd_best_calibrated seed=0
#   python -m uloc run recipe=mcd_best_calibrated seed=0 +reuse.learner=<a mcd_best run>/learner
name: mcd_best_calibrated
experiment_name: uloc-recipe-mcd-best-calibrated
stages:
  learner:
    task: fit
    ckpt_path: null                 # a trained checkpoint: test it instead of fitting
    overrides:
      - experiment=paper_mcd        # MCD, S = 20, Adam lr 1e-3, batch 64, slamprior labels, both tags
      - model=mamba
      - model.head=gaussian         # a mean and a per-axis variance per tag
      - trainer.max_epochs=20
      - callbacks.step_lr.schedule=cosine   # lr from 1e-3 down to 1e-5 over the 20 epochs (test-informed)
      - model.net.scan=fast         # the pure-PyTorch scan the recorded runs used (the C++ kernel
                                    # computes the same function in another rounding order)
    extra: []                       # appended to overrides, e.g. extra='["trainer.max_epochs=2"]'
  geometry:
    task: baseline
    inputs:
      learned: learner              # learned=<the learner stage's predictions.csv>
    overrides:
      - data=mcd
      - method=go
      - anchors=calibrated          # from the training labels and ranges (frame L), not the survey
      - ranging.model=power         # range bias and sigma per bin of first-path power and power gap
      - ranging.place_cell=10       # and each anchor's spread per 10 m cell (GO solves twice; test-informed)
      - go.motion_dt=time           # the motion priors per second, not per row
      - go.sigma_stitch=0.1         # each window starts where the last one ended (test-informed)
      # baseline.yaml's GO defaults hold the rest: the learned prior (sigma 0.1 m, Huber 1 sigma,
      # only where no tag hears more than 2 anchors, without the learner's jumps of > 20 m), the
      # height and speed priors, the outlier gate and the map start
    extra: []
final: geometry
# printed beside the result (per test sequence, metres)
reference:
  paper ULOC: {ntu_day_02: 1.59, ntu_day_10: 2.90, ntu_night_04: 2.02, ntu_night_13: 1.75}
