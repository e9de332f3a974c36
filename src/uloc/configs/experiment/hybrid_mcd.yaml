# @package _global_
# The learned half of the best MCD recipe so far (docs/experiments.md): the paper's protocol with
# the Mamba model, a Gaussian head and a 20-epoch schedule; then fuse it with GO:
#   python -m uloc fit experiment=hybrid_mcd seed=0 hydra.run.dir=<run>
#   python -m uloc baseline method=go data=mcd hydra.run.dir=<go run>
#   python -m uloc fuse learned=<run>/predictions.csv geometry=<go run>/predictions.csv
defaults:
  - paper_mcd
  - override /model: mamba

model:
  head: gaussian
trainer:
  max_epochs: 20
