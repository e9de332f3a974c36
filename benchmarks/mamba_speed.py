"""Training and inference speed of ULOC's Mamba network: ours against mambapy, in one run.

    pip install -e .[bench]          # mambapy 1.2.0, the paper's implementation
    python benchmarks/mamba_speed.py [--json] [--batch 64] [--infer-batch 512] [--seconds 8]
                                     [--scan kernel] [--compare-scan fast|none]

Same model, same size, same function on both sides: Linear(20 -> 128) + ReLU, + position
embedding, 4 Mamba blocks (d_model 128, d_state 16, expand 2, d_conv 4), ReLU, Linear(128 -> 6);
training = forward + MSE + backward + Adam step on a batch of windows of S = 20 steps; inference =
forward under no_grad. Reports windows per second: the median of ~0.5 s timed blocks, taken in
turns across all the implementations (so that a drift of the machine's speed hits them alike).

Ours is measured with ``--scan`` (default ``kernel``: the C++ CPU kernel, built on first use;
the JSON's ``kernel`` says whether it was loaded or the pure-PyTorch fallback ran) and, in the
same run, with ``--compare-scan`` (default ``fast``: the pure-PyTorch scan, no compiler needed
when eager).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import torch
from torch import nn

from uloc.models.mamba import MambaLocalizer, kernel


class MambapyLocalizer(nn.Module):
    """The paper's network built on mambapy's Mamba (its parallel scan)."""

    def __init__(self, input_dim, output_dim, d_model=128, n_layers=4, seq_len=20, pscan=True):
        super().__init__()
        from mambapy.mamba import Mamba, MambaConfig

        self.embed = nn.Linear(input_dim, d_model)
        self.pos = nn.Parameter(torch.zeros(seq_len, d_model))
        self.mamba = Mamba(MambaConfig(d_model=d_model, n_layers=n_layers, pscan=pscan))
        self.head = nn.Linear(d_model, output_dim)

    def forward(self, x):
        h = torch.relu(self.embed(x)) + self.pos[: x.shape[1]]
        return self.head(torch.relu(self.mamba(h)))


class Variant:
    """One implementation's training step and inference call on fixed random batches."""

    def __init__(self, name: str, net: nn.Module, sizes, compile: bool = False):
        batch, infer_batch, seq_len, n_in, n_out = sizes
        torch.manual_seed(0)
        self.name, self.net = name, net
        self.model = torch.compile(net) if compile else net
        self.x, self.y = torch.rand(batch, seq_len, n_in), torch.rand(batch, seq_len, n_out)
        self.xi = torch.rand(infer_batch, seq_len, n_in)
        # the same fused Adam on every side (what UWBLocalizer uses)
        self.opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
        self.windows = {"train": batch, "infer": infer_batch}

    def train(self):
        self.opt.zero_grad(set_to_none=True)
        loss = nn.functional.mse_loss(self.model(self.x), self.y)
        loss.backward()
        self.opt.step()

    def infer(self):
        with torch.no_grad():
            self.model(self.xi)


def interleaved(variants: list[Variant], phase: str, seconds: float, block: float = 0.5) -> dict[str, float]:
    """Windows/s of each variant in ``phase`` (train | infer): after a warm-up (which pays any
    compile time), timed blocks of ~``block`` s taken in turn, variant after variant, until each
    has ``seconds`` of them; the median block. Taking turns makes the comparison fair on a
    machine whose speed drifts over minutes."""
    calls, per_block, samples = {}, {}, {}
    for v in variants:
        v.net.train(phase == "train")
        fn = v.train if phase == "train" else v.infer
        for _ in range(3):
            fn()
        t0 = time.perf_counter()
        fn()
        calls[v.name] = fn
        per_block[v.name] = max(1, int(block / max(time.perf_counter() - t0, 1e-6)))
        samples[v.name] = []
    rounds = max(3, int(seconds / block))
    for _ in range(rounds):
        for v in variants:
            t0 = time.perf_counter()
            for _ in range(per_block[v.name]):
                calls[v.name]()
            samples[v.name].append((time.perf_counter() - t0) / per_block[v.name])
    return {v.name: v.windows[phase] / statistics.median(samples[v.name]) for v in variants}


def build_variants(label: str, net: nn.Module, sizes, compile: bool, result: dict) -> list[Variant]:
    """``label`` eager and (when ``compile`` and possible) compiled; a compile failure is
    recorded in ``result`` and the eager numbers stand."""
    variants = [Variant(f"{label}eager", net, sizes)]
    if compile:
        try:
            v = Variant(f"{label}compiled", net, sizes, compile=True)
            v.train()  # compiles here, or fails
            variants.append(v)
        except Exception as exc:  # no compiler here
            result[f"{label}compile_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
    return variants


def summarize(label: str, speeds: dict[str, dict[str, float]], result: dict) -> None:
    """``<label>eager_*``, ``<label>compiled_*`` and the better of the two as ``<label>train/infer_windows_per_s``."""
    result[f"{label}compiled"] = f"{label}compiled" in speeds["train"]
    for phase in ("train", "infer"):
        for mode in ("eager", "compiled"):
            if f"{label}{mode}" in speeds[phase]:
                result[f"{label}{mode}_{phase}_windows_per_s"] = speeds[phase][f"{label}{mode}"]
        result[f"{label}{phase}_windows_per_s"] = max(
            value for key, value in speeds[phase].items() if key in (f"{label}eager", f"{label}compiled"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--batch", type=int, default=64, help="training batch (windows)")
    ap.add_argument("--infer-batch", type=int, default=512, help="inference batch (windows)")
    ap.add_argument("--seq-len", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=8.0, help="timed seconds per implementation and phase")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--scan", default="kernel", help="our scan implementation (the headline numbers)")
    ap.add_argument("--compare-scan", default="fast", help="a second scan measured in the same run, or none")
    ap.add_argument("--no-mambapy", action="store_true", help="skip the mambapy side")
    ap.add_argument("--no-compile", action="store_true", help="measure our model eagerly only")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    n_in, n_out = 20, 6
    ours = MambaLocalizer(n_in, n_out, seq_len=args.seq_len, scan=args.scan)
    params = sum(p.numel() for p in ours.parameters())
    result = {
        "params": params,
        "batch": args.batch,
        "infer_batch": args.infer_batch,
        "seq_len": args.seq_len,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "scan": args.scan,
    }
    result["kernel"] = kernel.available()
    sizes = (args.batch, args.infer_batch, args.seq_len, n_in, n_out)
    variants = build_variants("", ours, sizes, not args.no_compile, result)
    if args.compare_scan != "none":
        other = MambaLocalizer(n_in, n_out, seq_len=args.seq_len, scan=args.compare_scan)
        result["compare_scan"] = args.compare_scan
        variants += build_variants("compare_", other, sizes, not args.no_compile, result)
    if not args.no_mambapy:
        try:
            theirs = MambapyLocalizer(n_in, n_out, seq_len=args.seq_len)
        except ImportError:
            sys.exit("mambapy is not installed: pip install -e .[bench] (or pass --no-mambapy)")
        result["mambapy_params"] = sum(p.numel() for p in theirs.parameters())
        variants.append(Variant("mambapy_", theirs, sizes))
    speeds = {phase: interleaved(variants, phase, args.seconds) for phase in ("train", "infer")}
    summarize("", speeds, result)
    if args.compare_scan != "none":
        summarize("compare_", speeds, result)
    if not args.no_mambapy:
        result["mambapy_train_windows_per_s"] = speeds["train"]["mambapy_"]
        result["mambapy_infer_windows_per_s"] = speeds["infer"]["mambapy_"]
        result["train_speedup"] = result["train_windows_per_s"] / result["mambapy_train_windows_per_s"]
        result["infer_speedup"] = result["infer_windows_per_s"] / result["mambapy_infer_windows_per_s"]
    if args.json:
        print(json.dumps(result))
        return
    print(f"Mamba localizer, {params:,} parameters, S={args.seq_len}, {result['threads']} threads, torch {torch.__version__}")
    print(f"{'':<26} {'train w/s':>12} {'infer w/s':>12}   (train batch {args.batch}, infer batch {args.infer_batch})")
    rows = [(args.scan, "")] + ([(args.compare_scan, "compare_")] if args.compare_scan != "none" else [])
    for scan, prefix in rows:
        label = f"{scan} (fallback)" if scan == "kernel" and not result["kernel"] else scan
        print(f"{'uloc ' + label + ' eager':<26} {result[prefix + 'eager_train_windows_per_s']:>12.0f} "
              f"{result[prefix + 'eager_infer_windows_per_s']:>12.0f}")
        if result.get(prefix + "compiled"):
            print(f"{'uloc ' + label + ' compiled':<26} {result[prefix + 'compiled_train_windows_per_s']:>12.0f} "
                  f"{result[prefix + 'compiled_infer_windows_per_s']:>12.0f}")
        elif prefix + "compile_error" in result:
            print(f"(torch.compile unavailable: {result[prefix + 'compile_error']})")
    if "mambapy_train_windows_per_s" in result:
        print(f"{'mambapy 1.2.0':<26} {result['mambapy_train_windows_per_s']:>12.0f} {result['mambapy_infer_windows_per_s']:>12.0f}")
        print(f"{'speedup (' + args.scan + ', best)':<26} {result['train_speedup']:>11.1f}x {result['infer_speedup']:>11.1f}x")


if __name__ == "__main__":
    main()
