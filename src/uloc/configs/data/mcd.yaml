# MCD NTU campus (packed CSVs under <data root>/mcd/<label_source>/<sequence>_packed.csv)
_target_: uloc.data.mcd.MCDDataModule
name: mcd
root: ${paths.data_dir}
label_source: slamprior   # slamprior (frame L, the paper's labels) | gndtruth (frame G)
tags: both                # both (20 inputs, 6 outputs) | tag0 | tag1 (10 inputs, 3 outputs)
features: ranges          # ranges (the paper) | ranges+power (adds fps/rss columns)
seq_len: 20
min_anchors: 1
batch_size: 64
eval_batch_size: 512
num_workers: 0
# validation: the last val_fraction of every training sequence (no window crosses the cut);
# sequences listed in `val` are added whole. Test sequences are never used for validation.
val_fraction: 0.1
# test positions farther than this (m) from every training position count as "uncovered"
coverage_radius: 10.0
# spatial hold-out: training and validation rows whose tag midpoint lies in this disc (xy, label
# frame, m) are dropped, e.g. {center: [120, -40], radius: 60}; null: none
holdout_region: null
# the paper's split. A named sequence that is absent is an error, except those in `optional`
# (the paper's sequences our copy of MCD lacks: skipped with one log line); on_missing: skip
# skips any absent sequence.
on_missing: error
optional: [ntu_day_01, ntu_day_03, ntu_day_07, ntu_day_08, ntu_night_01, ntu_night_02, ntu_night_05,
           ntu_night_06, ntu_night_07, ntu_night_08, ntu_night_10, ntu_night_11]
train: [ntu_day_01, ntu_day_03, ntu_day_04, ntu_day_05, ntu_day_06, ntu_day_07, ntu_day_08, ntu_day_09,
        ntu_night_01, ntu_night_03, ntu_night_05, ntu_night_06, ntu_night_07, ntu_night_08, ntu_night_09,
        ntu_night_10, ntu_night_11, ntu_night_12]
val: []
test: [ntu_day_02, ntu_day_10, ntu_night_02, ntu_night_04, ntu_night_13]
