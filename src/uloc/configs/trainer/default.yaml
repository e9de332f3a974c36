_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto         # GPU when present, else CPU
devices: 1
max_epochs: 30
log_every_n_steps: 50
deterministic: false
enable_progress_bar: true
enable_model_summary: false
num_sanity_val_steps: 0
