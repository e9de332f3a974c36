# python -m uloc predict ckpt_path=<file.ckpt> input=<packed CSV> [--stream] [out=<csv>]
# The data format, window length and scaler come from the checkpoint (the config it was trained
# with); the input file may be any sequence in that format, labelled or not.
defaults:
  - _self_
  - paths: default
  - data: null

task_name: predict
seed: 0
ckpt_path: ???
input: ???
# where the predictions go (default: <run dir>/predictions.csv)
out: null
# true (or --stream): feed the rows one at a time to the constant-cost streamer
stream: false
# window: the batch-mode result at every row once seq_len rows are in (exact);
# recurrent: one Mamba state, unbounded context (Mamba with pos_embedding=none only)
stream_mode: window
# torch.compile the per-row step (the first row then takes seconds; eager if compiling fails)
stream_compile: false
# windows per forward pass in batch mode
batch_size: 512

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
