# SLURM sweeps with hydra-submitit-launcher: one SLURM job per sweep point (a job array).
#   python -m uloc fit -m hydra/launcher=slurm experiment=paper_grid hydra.launcher.partition=gpu
# Every field of the plugin's submitit_slurm config can be overridden (hydra.launcher.<field>);
# the ones that matter here:
defaults:
  - submitit_slurm
# wall-clock limit per job (minutes): one paper run is 150 epochs (see README "Running at scale")
timeout_min: 720
# SLURM partition / account / QoS of your cluster (null: the cluster's default)
partition: null
account: null
qos: null
# nodes per job and tasks per node: for DDP set tasks_per_node = trainer.devices and
# nodes = trainer.num_nodes; srun then starts one process per device (Lightning does not re-launch)
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
# CPU cores per task: the job's torch thread budget (ULOC_NUM_THREADS overrides it)
cpus_per_task: 8
mem_gb: 32
# at most this many jobs of the array run at once
array_parallelism: 64
# shell lines run before the job, e.g. ["source ~/venvs/uloc/bin/activate"]
setup: []
# submitit's logs and pickles, per job
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
# the SLURM job name
name: uloc-${task_name}
