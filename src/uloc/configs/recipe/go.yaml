# @package recipe
# Geometry only: the best recipe's geometric stage without its learned prior (range-only graph
# optimization with the surveyed anchors, the power and place range models, the motion priors per
# second, stitched windows), so a report shows what the learner adds.
#   python -m uloc run recipe=go
name: go
experiment_name: uloc-recipe-go
stages:
  geometry:
    task: baseline
    overrides:
      - data=mcd
      - method=go
      - anchors=surveyed
      - ranging.model=power
      - ranging.place_cell=10
      - go.motion_dt=time
      - go.sigma_stitch=0.1
    extra: []
final: geometry
# printed beside the result (per test sequence, metres)
reference:
  paper ULOC: {ntu_day_02: 1.59, ntu_day_10: 2.90, ntu_night_04: 2.02, ntu_night_13: 1.75}
