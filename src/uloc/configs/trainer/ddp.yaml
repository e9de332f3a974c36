# Data-parallel training with Lightning's DDP: one process per device, on one or more nodes.
#   python -m uloc fit trainer=ddp trainer.devices=4                    # 4 GPUs (or 4 CPU processes)
#   python -m uloc fit trainer=ddp trainer.devices=8 trainer.num_nodes=2 # 2 nodes x 8 GPUs
# On CPU the processes use the gloo backend, on GPUs nccl (Lightning's choice). Each rank
# trains on its share of every epoch (the global batch is devices x data.batch_size);
# validation and test shard the windows without padding and gather them, so the test counts
# and predictions equal a one-process run's. Only global rank 0 writes files and logs to MLflow.
# Lightning starts the other local ranks by re-running the command line; under SLURM
# (srun, one task per device) or torchrun the processes come from the cluster instead.
defaults:
  - default
accelerator: auto
devices: 2
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  # the buffers (the input/output scaler) are equal on every rank; broadcasting them in each
  # forward would be a collective that evaluation shards of unequal length cannot match
  broadcast_buffers: false
