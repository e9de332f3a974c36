# @package _global_
# The best MCD recipe so far (docs/experiments.md, Ideas 4, 5, 8, 10, 11, 12): GO with the power range model
# and a learned prior. Its learned half is this config, hybrid_mcd (Mamba, Gaussian head, 20
# epochs) with the cosine schedule; the learner's estimates then tie GO's positions at the steps
# at which no tag hears more than two anchors:
#   python -m uloc fit experiment=go_prior_mcd seed=0 hydra.run.dir=<run>
#   python -m uloc baseline method=go data=mcd ranging.model=power learned=<run>/predictions.csv seed=0 \
#     go.motion_dt=time go.sigma_stitch=0.1 ranging.place_cell=10
# (the motion priors per second, each GO window started where the last one ended, and each
# anchor's range spread by place: Ideas 10, 11 and 12, all chosen on the spatial hold-out;
# without ranging.place_cell the recipe of Idea 11, without the two go.* overrides too that of
# Idea 8)
# (the recorded runs used the pure-PyTorch scan: add model.net.scan=fast to rerun them exactly)
defaults:
  - hybrid_mcd

callbacks:
  step_lr:
    schedule: cosine
