# python -m uloc record run=<run folder> out=results/<date>/<name>.json [note="..."]
# A finished run's metrics.json and run.json as one result file (see uloc.tasks.record).
defaults:
  - _self_

task_name: record
run: ???          # the run folder (hydra.run.dir of a fit/test/baseline/fuse/smooth run)
out: ???          # the result file to write (.json); its name less _seed<n> is its column in aggregate
note: null        # free text kept in the file, e.g. why a run was resumed
overwrite: false  # replace an existing result file

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
