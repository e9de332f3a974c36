# @package _global_
# The best MCD recipe so far (docs/experiments.md, Ideas 4 and 5): GO with the power range model
# and a learned prior. Its learned half is this config, hybrid_mcd (Mamba, Gaussian head, 20
# epochs) with the cosine schedule; the learner's estimates then tie GO's positions at the steps
# at which no tag hears more than two anchors:
#   python -m uloc fit experiment=go_prior_mcd seed=0 hydra.run.dir=<run>
#   python -m uloc baseline method=go data=mcd ranging.model=power learned=<run>/predictions.csv seed=0 \
#     go.motion_dt=time go.sigma_stitch=0.1
# (the motion priors per second and each GO window started where the last one ended: Ideas 10
# and 11, both chosen on the spatial hold-out; without the two go.* overrides, the recipe of
# Idea 8)
# (the recorded runs used the pure-PyTorch scan: add model.net.scan=fast to rerun them exactly)
defaults:
  - hybrid_mcd

callbacks:
  step_lr:
    schedule: cosine
