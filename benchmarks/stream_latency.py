"""Per-row streaming latency of the Mamba model on ONE CPU thread: what a robot pays every 50 ms.

    pip install -e .[bench]          # mambapy 1.2.0 for the paper's pipeline (optional)
    python benchmarks/stream_latency.py [--json] [--rows 400] [--no-compile]

The paper's defaults (20 inputs, 6 outputs, d_model 128, 4 layers, S = 20), random weights
(latency does not depend on them). Rows of one stream are pushed one at a time; each row's
latency is timed and the median and 99th percentile over the rows after a warm-up are reported.

* paper pipeline: mambapy, re-running the 20-row window at every row;
* rolling window: our network re-run on the last 20 rows (what ``predict --stream`` does for
  models that cannot step);
* window stream: our exact sliding-window streamer (20 recurrent slots, one batched step per
  row; the batch-mode numbers) — the paper's model with its learned position embedding;
* recurrent stream: one recurrent Mamba step per row, for a model trained with
  ``pos_embedding=none`` (unbounded context; not the batch-mode numbers by design).

Each of ours eager and with ``torch.compile`` (``compile=True`` in :mod:`uloc.models.streaming`).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections import deque

import numpy as np
import torch

from uloc.models.module import UWBLocalizer
from uloc.models.streaming import RollingStream, make_stream

MAMBA = {"_target_": "uloc.models.mamba.MambaLocalizer", "d_model": 128, "n_layers": 4, "d_state": 16,
         "expand": 2, "d_conv": 4, "seq_len": 20}


def module(pos_embedding: str) -> UWBLocalizer:
    torch.manual_seed(0)
    return UWBLocalizer(net={**MAMBA, "pos_embedding": pos_embedding}, input_dim=20, output_dim=6).eval()


def latency(push, rows: torch.Tensor, warmup: int) -> tuple[float, float]:
    """(median, p99) milliseconds per row after ``warmup`` rows."""
    times = []
    for i, row in enumerate(rows):
        t0 = time.perf_counter()
        push(row)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    times = np.asarray(times) * 1e3
    return float(np.median(times)), float(np.percentile(times, 99))


def mambapy_push(seq_len: int = 20):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from mamba_speed import MambapyLocalizer

    torch.manual_seed(0)
    net = MambapyLocalizer(20, 6).eval()
    buffer: deque[torch.Tensor] = deque(maxlen=seq_len)

    @torch.inference_mode()
    def push(row):
        buffer.append(row)
        if len(buffer) == seq_len:
            return net(torch.stack(list(buffer))[None])[0, -1]
        return None

    return push


def variants(compile_too: bool) -> dict[str, tuple]:
    """name -> (kind, compile): each is timed in a fresh process, so one variant's compiled
    graphs (torch.compile caches them per code object) cannot slow another's lookups."""
    out = {"paper pipeline (mambapy, re-run 20-row window)": ("mambapy", False)}
    for compile in ([False, True] if compile_too else [False]):
        tag = "compiled" if compile else "eager"
        out[f"rolling window, {tag}"] = ("rolling", compile)
        out[f"window stream (exact, learned pos.), {tag}"] = ("window", compile)
        out[f"recurrent stream (pos_embedding=none), {tag}"] = ("recurrent", compile)
    return out


def measure(kind: str, compile: bool, n_rows: int, warmup: int) -> tuple[float, float]:
    torch.set_num_threads(1)
    rows = torch.rand(n_rows + warmup, 20, generator=torch.Generator().manual_seed(0)) * 30
    if kind == "mambapy":
        push = mambapy_push()
    elif kind == "rolling":
        push = RollingStream(module("learned"), 20, compile=compile).push
    elif kind == "window":
        push = make_stream(module("learned"), 20, compile=compile).push
    else:
        push = make_stream(module("none"), 20, mode="recurrent", compile=compile).push
    return latency(push, rows, warmup)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=400)
    parser.add_argument("--warmup", type=int, default=40)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    parser.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    parser.add_argument("--one", nargs=2, metavar=("KIND", "COMPILE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:  # a child process: one variant, one JSON line
        print(json.dumps(measure(args.one[0], args.one[1] == "1", args.rows, args.warmup)))
        return
    import subprocess

    results = {}
    for name, (kind, compile) in variants(not args.no_compile).items():
        res = subprocess.run([sys.executable, __file__, "--one", kind, str(int(compile)), "--rows", str(args.rows),
                              "--warmup", str(args.warmup)], capture_output=True, text=True)
        if res.returncode != 0:
            why = "mambapy not installed (pip install -e .[bench])" if "mambapy" in res.stderr else res.stderr.strip()[-300:]
            print(f"{name}: skipped: {why}", file=sys.stderr)
            continue
        results[name] = tuple(json.loads(res.stdout.strip().splitlines()[-1]))
    if args.json:
        print(json.dumps({k: {"median_ms": v[0], "p99_ms": v[1]} for k, v in results.items()}
                         | {"threads": 1, "torch": torch.__version__, "machine": platform.processor() or platform.machine()}))
        return
    width = max(map(len, results))
    print(f"per-row latency, 1 thread, torch {torch.__version__}, {args.rows} rows after {args.warmup} warm-up")
    print(f"{'streamer':<{width}}  {'median ms':>9}  {'p99 ms':>7}")
    for name, (med, p99) in results.items():
        print(f"{name:<{width}}  {med:>9.3f}  {p99:>7.3f}")


if __name__ == "__main__":
    main()
