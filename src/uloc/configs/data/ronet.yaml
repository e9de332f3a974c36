# RoNet indoor data (<data root>/ronet/{val,test}/<file>.csv); errors in centimetres, 2-D.
# RoNet's own training files are absent from our copy: train on three val/ files, validate on
# the fourth, test on the published test files.
_target_: uloc.data.ronet.RoNetDataModule
name: ronet
root: ${paths.data_dir}
train: [val/02-22, val/02-25, val/02_11_00-28]
val: [val/02-32]
test: [test/02-38, test/fast-02-27]
n_anchors: 8
seq_len: 20
min_anchors: 1
batch_size: 64
eval_batch_size: 512
num_workers: 0
val_fraction: 0.0
