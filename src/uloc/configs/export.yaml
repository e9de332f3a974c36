# python -m uloc export ckpt_path=<file.ckpt> [format=export|torchscript] [out=<file>]
# Load with torch.export.load(<model.pt2>).module() (format export) or torch.jit.load(<model.pt>)
# (format torchscript, also from C++); call it on unscaled windows (B, seq_len, input_dim).
# python -m uloc export recipe=mcd_best_online ckpt_path=<learner.ckpt> [out=<folder>]
# writes the whole online localizer as one folder (a bundle: learner, site, range models, prior
# map, GO's options), which predict bundle=<folder> input=<csv> --stream runs without the
# training data (uloc.tasks.localizer).
defaults:
  - _self_
  - paths: default
  - data: null
  - recipe: null

task_name: export
seed: 0
ckpt_path: ???
# default: <run dir>/model.pt2 (export) or model.pt (torchscript); with recipe=, <run dir>/bundle
out: null
# export: torch.export (PyTorch's current path); torchscript: torch.jit (deprecated, C++ loadable)
format: export
# window length traced into the file (default: the checkpoint's data.seq_len)
seq_len: null

# with recipe=: the recipe run's folder, where its overrides name {run_dir} (e.g. demo_sim's data)
recipe_dir: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
