# python -m uloc predict ckpt_path=<file.ckpt> input=<packed CSV> [--stream] [out=<csv>]
# python -m uloc predict recipe=mcd_best_online ckpt_path=<learner.ckpt> input=<csv> --stream
# python -m uloc predict bundle=<export recipe=... folder> input=<csv> --stream
# The data format, window length and scaler come from the checkpoint (the config it was trained
# with); the input file may be any sequence in that format, labelled or not. With a recipe or a
# bundle, the whole localizer runs row by row (the learner and GO online: uloc.tasks.localizer):
# from a recipe it is fitted on the recipe's training data; a bundle carries all it needs.
defaults:
  - _self_
  - paths: default
  - data: null
  - recipe: null

task_name: predict
seed: 0
ckpt_path: null   # the learner's checkpoint (not with bundle=)
input: ???
# an exported localizer folder (python -m uloc export recipe=...)
bundle: null
# the input's site file: with recipe= or bundle=, its anchors must be the localizer's (default: the
# site.yaml of the data layout the input lies in, <root>/<data>/site.yaml, where there is one)
site: null
# where the predictions go (default: <run dir>/predictions.csv)
out: null
# true (or --stream): feed the rows one at a time to the constant-cost streamer
stream: false
# window: the batch-mode result at every row once seq_len rows are in (exact);
# recurrent: one Mamba state, unbounded context (Mamba with pos_embedding=none only)
stream_mode: window
# torch.compile the per-row step (the first row then takes seconds; eager if compiling fails);
# with recipe= or bundle=, the localizer's learner, compiled before the first row (tens of seconds
# on 2 cores; ~3x faster per window after, docs/experiments.md): what a real-time localizer wants
stream_compile: false
# windows per forward pass in batch mode
batch_size: 512

# with recipe=: the recipe run's folder, where its overrides name {run_dir} (e.g. demo_sim's data)
recipe_dir: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
