# python -m uloc export ckpt_path=<file.ckpt> [format=export|torchscript] [out=<file>]
# Load with torch.export.load(<model.pt2>).module() (format export) or torch.jit.load(<model.pt>)
# (format torchscript, also from C++); call it on unscaled windows (B, seq_len, input_dim).
defaults:
  - _self_
  - paths: default
  - data: null

task_name: export
seed: 0
ckpt_path: ???
# default: <run dir>/model.pt2 (export) or model.pt (torchscript)
out: null
# export: torch.export (PyTorch's current path); torchscript: torch.jit (deprecated, C++ loadable)
format: export
# window length traced into the file (default: the checkpoint's data.seq_len)
seq_len: null

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
