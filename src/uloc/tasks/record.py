"""``record``: a finished run folder as a result file, the form in which results are committed.

    python -m uloc record run=<run folder> out=results/<date>/<name>.json [note="..."]

Every ``fit``, ``test``, ``baseline``, ``fuse`` and ``smooth`` run writes ``metrics.json`` and, beside
it, ``run.json``: how the run came about (the command that reproduces it, the git commit of the
code the process started on, the machine, threads, MLflow run, when it finished, whether it was
resumed) and its learning curve (validation RMSE and seconds per epoch, from the MLflow store).
``record`` joins the two into one JSON file, ``{"command", "code", "machine", ..., "metrics"}``,
which ``aggregate files=...`` reads (one column per file name less its ``_seed<n>``). The run
folders hold checkpoints and predictions and stay where they ran; result files are small and
are committed.

Written here rather than taken from MLflow: MLflow's run holds the parameters, not the command
line that a reader can paste, and its git tag is the commit at the run's first start (kept, as
``code_at_start``, where a resumed run's last process ran other code).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shlex
import statistics
import subprocess
import time
from pathlib import Path

from omegaconf import DictConfig

from uloc.errors import ULocError, read_json

log = logging.getLogger("uloc")

#: overrides that say where outputs go, not what was computed: left out of the recorded command
_PLACEMENT = ("hydra.run.dir=", "paths.output_dir=", "hydra.sweep.dir=", "hydra.sweep.subdir=", "hydra.job.chdir=")
#: the learning-curve metrics kept in run.json (whichever the run logged)
RUN_HISTORY_KEYS = ("val/rmse", "val/rmse_cm", "train/epoch_time_s")


def machine_description() -> str:
    """The CPU model (``/proc/cpuinfo``'s where there is one), the cores this process may use,
    and the GPU ``torch`` sees, e.g. ``Intel(R) Xeon(R) CPU @ 2.60GHz, 2 cores, CPU only``."""
    import torch

    cpu = ""
    try:
        cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name")), "")
    except OSError:
        pass
    cpu = cpu or platform.processor() or platform.machine() or "unknown CPU"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only"
    return f"{cpu}, {cores} cores, {gpu}"


def code_version() -> str:
    """The git commit the package's checkout is at now (``<sha> + uncommitted changes`` where
    ``src/uloc`` differs from it), else ``uloc <version>`` (an installed copy, e.g. in a virtual
    environment, even one inside a checkout)."""
    import uloc

    package = Path(uloc.__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(package), *args], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()

    try:
        git("ls-files", "--error-unmatch", "__init__.py")  # a checkout of uloc, not a copy inside another repo
        sha = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return f"uloc {uloc.__version__}"
    return f"{sha} + uncommitted changes" if dirty else sha


#: the code_version() of this process's source when its task started (note_code_version): the
#: checkout may move on during a run of hours, the modules this process loaded do not
_CODE_AT_START: str | None = None


def note_code_version() -> None:
    """Remember the code this process runs, at its start (the CLI calls this before a task), so
    that run.json names it rather than whatever the checkout holds when the run finishes."""
    global _CODE_AT_START
    _CODE_AT_START = code_version()


def run_command(cfg: DictConfig, out: Path) -> tuple[str | None, bool]:
    """The command line that reproduces this run, and whether it resumed: the verb and the
    user's overrides (Hydra's record of them), less where outputs went and less a ``fit``'s
    ``ckpt_path=`` to a checkpoint of its own folder (a resume, which computes the same run).
    None for a task called from Python with a composed config (no command line)."""
    from hydra.core.hydra_config import HydraConfig

    stage = cfg.get("stage")
    if stage is not None and stage.get("command"):  # a recipe's stage (uloc.tasks.run): its own command
        ckpt = cfg.get("ckpt_path")
        own = (out / "checkpoints").resolve()
        return str(stage.command), bool(ckpt) and Path(str(ckpt)).resolve().parent == own
    if not HydraConfig.initialized():
        return None, bool(cfg.get("ckpt_path"))
    verb = str(cfg.get("task_name", "fit"))
    overrides = list(HydraConfig.get().overrides.task)
    kept, resumed = [], False
    own = (out / "checkpoints").resolve()
    for item in overrides:
        if item.startswith(_PLACEMENT):
            continue
        if verb == "fit" and item.startswith("ckpt_path="):
            path = Path(item.split("=", 1)[1])
            if path.resolve().parent == own:
                resumed = True
                continue
        kept.append(shlex.quote(item))
    return " ".join(["python -m uloc", verb, *kept]), resumed


def write_run_info(out: Path, cfg: DictConfig, mlf=None, history: dict | None = None) -> Path:
    """Write ``out/run.json`` (see the module doc); ``mlf``: the run's MLflow logger, if any;
    ``history``: its metrics per epoch as ``uloc.tasks.tracking.metric_history`` read them."""
    import torch

    command, resumed = run_command(cfg, out)
    info = {"command": command, "code": _CODE_AT_START or code_version(), "machine": machine_description(),
            "threads": torch.get_num_threads(), "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "resumed": resumed, "data_root": str(cfg.get("paths", {}).get("data_dir", "")) or None}
    if mlf is not None:
        info["mlflow"] = {"run_id": mlf.run_id, "experiment": mlf._experiment_name,
                          "tracking_uri": str(mlf._tracking_uri)}
        try:
            start = mlf.experiment.get_run(mlf.run_id).data.tags.get("mlflow.source.git.commit")
        except Exception as exc:  # provenance beyond the command is a convenience: never lose a run over it
            log.warning("run.json: no start commit from MLflow: %s: %s", type(exc).__name__, exc)
            start = None
        if start and not info["code"].startswith(start):
            info["code_at_start"] = start
    curves = {k: [v for _, v in history[k]] for k in RUN_HISTORY_KEYS if (history or {}).get(k)}
    if curves:
        info["history"] = curves
    path = out / "run.json"
    path.write_text(json.dumps(info, indent=1) + "\n")
    return path


def _read_json(path: Path, what: str) -> dict:
    why = "did not reach its test" + (", or predates run.json" if what == "run.json" else "")
    data = read_json(path, what, f"no {what} (not a finished run folder: {path.parent.name} {why})")
    if not isinstance(data, dict):
        raise ULocError(f"{path}: not a {what} (not a JSON object)")
    return data


def result_record(run: Path, note: str | None = None) -> dict:
    """The result file's content for the finished run folder ``run``."""
    if not run.is_dir():
        raise ULocError(f"run={run}: no such run folder")
    metrics = _read_json(run / "metrics.json", "metrics.json")
    info = _read_json(run / "run.json", "run.json")
    missing = [k for k in ("command", "code", "machine") if k not in info]
    if missing:
        raise ULocError(f"{run / 'run.json'}: lacks {', '.join(missing)}")
    if not info["command"]:
        raise ULocError(f"{run / 'run.json'}: no command (the run was started from Python, not from "
                        "python -m uloc): nothing a reader could rerun")
    record = {k: v for k, v in info.items() if k != "history"}
    if note:
        record["note"] = str(note)
    best = [p.name for p in (run / "checkpoints").glob("best-*.ckpt")]
    if len(best) == 1:  # fit keeps the one best by validation (save_top_k=1), the one it tested
        record["best_checkpoint"] = best[0]
        epoch = best[0][len("best-"):-len(".ckpt")].split("-")[0]
        if epoch.isdigit():
            record["best_epoch"] = int(epoch)
    history = info.get("history") or {}
    for key in ("val/rmse", "val/rmse_cm"):
        if history.get(key):
            record[key.replace("/", "_") + "_per_epoch"] = [round(v, 4) for v in history[key]]
    times = history.get("train/epoch_time_s") or []
    if times:
        record["seconds_per_epoch_median"] = round(statistics.median(times), 1)
    record["metrics"] = metrics
    return record


def record(cfg: DictConfig):
    run, out = Path(str(cfg.run)), Path(str(cfg.out))
    if out.suffix != ".json":
        raise ULocError(f"out={out}: a result file is a .json file")
    data = result_record(run, cfg.get("note"))
    if out.exists() and not cfg.get("overwrite", False):
        raise ULocError(f"out={out}: exists (overwrite=true to replace it)")
    import tempfile

    from uloc.evaluation.aggregate import read_result_files

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".record-") as tmp:
        staged = Path(tmp) / out.name  # the same name: its seed is checked against the command's
        staged.write_text(json.dumps(data, indent=1) + "\n")
        try:  # what aggregate files= will read: a bad record never lands
            read_result_files([str(staged)])
        except ULocError as exc:
            raise ULocError(str(exc).replace(str(staged), f"out={out}")) from None
        os.replace(staged, out)
    print(f"[uloc] record: {out} ({data['command']}; code {data['code']}; {data['machine']})", flush=True)
    metrics = {k: v for k, v in data["metrics"].items() if isinstance(v, (int, float))}
    return metrics, {"path": out}
