# @package recipe
# Geometry only on RoNet, without the anchors' positions (RoNet does not publish them): GO on
# GTSAM with every anchor's position, range scale and offset self-calibrated from the training
# files' labels and ranges, the tag on the plane of its 2-D labels (uloc.tasks.baseline.in_space).
# Every value below was chosen on the validation file val/02-32 (data.test=[val/02-32]
# data.val=[]) before the recipe ran on the test files: 4.88 cm there with GO's MCD defaults,
# 3.41 with these (each step: docs/experiments.md, 2026-12-24).
#   python -m uloc run recipe=ronet_go
name: ronet_go
experiment_name: uloc-recipe-ronet-go
stages:
  geometry:
    task: baseline
    overrides:
      - data=ronet
      - method=go
      - anchors=calibrated          # RoNet publishes no anchor positions
      - calibration.f_scale=0.05    # the calibration's Huber threshold, m (MCD's default is 0.5)
      - go.backend=gtsam            # 8x faster than scipy here, the same RMSE within 0.04 cm
      - go.sigma_range=0.07         # m: the calibrated ranges' rms residual is 0.05-0.08 m
      - go.loss=cauchy              # Pozyx ranges have heavy tails: Cauchy beat Huber
      - go.f_scale=0.5              # the loss's threshold, sigmas
      - go.sigma_acc=0.1            # m/s^2: a slow indoor robot (MCD's vehicle: 2)
      # baseline.yaml's GO defaults hold the rest (on a 6 m room the outlier gate, the map start
      # and the speed prior do not act; the height prior holds the tag on its plane)
    extra: []
final: geometry
# printed beside the result (centimetres, over both test files)
reference:
  paper ULOC: {overall: 3.06}
