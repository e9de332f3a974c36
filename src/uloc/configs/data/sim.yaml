# Simulated site in the MCD layout, generated into the run directory: no download needed.
_target_: uloc.data.sim.SimDataModule
name: sim
root: ${paths.output_dir}/sim_data
n_train: 4
n_test: 2
train_rows: 1200
test_rows: 600
sim_seed: 0
sim: {}                   # SimConfig fields, e.g. +data.sim.noise_std=0.2 +data.sim.max_range=50
# the split among the simulated sequences (null: sim_train_* to train, sim_test_* to test), e.g.
# for cross-validation over all of them
train: null
test: null
val: []
label_source: slamprior
tags: both
features: ranges
seq_len: 20
min_anchors: 1
batch_size: 64
eval_batch_size: 512
num_workers: 0
val_fraction: 0.1
# test positions farther than this (m) from every training position count as "uncovered"
coverage_radius: 10.0
# spatial hold-out: training and validation rows whose tag midpoint lies in this disc (xy, label
# frame, m) are dropped, e.g. {center: [120, -40], radius: 60}; null: none
holdout_region: null
