"""``perturb``: a packed MCD CSV with anchor and radio faults injected (uloc.data.faults).

    python -m uloc perturb input=<csv> out=<csv> 'faults=[{kind: dead, anchor: 3}]' [seed=0]
    python -m uloc perturb input=<csv> out=<csv> 'faults=[{kind: bias, anchor: 1, meters: 1.0}, {kind: dropout, rate: 0.3}]'

Writes ``out`` (the same layout, labels and times unchanged) and ``<out>.faults.json`` (the
faults, the seed and what each changed); deterministic given the seed.
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from uloc.data.faults import Fault, apply
from uloc.data.readers import read_mcd_csv, write_mcd_csv
from uloc.errors import ULocError


def perturb(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    src, out = Path(str(cfg.input)), Path(str(cfg.out))
    if src.resolve() == out.resolve():
        raise ULocError(f"out={out}: the same file as the input; write the perturbed copy elsewhere")
    seq = read_mcd_csv(src)
    specs = OmegaConf.to_container(cfg.faults, resolve=True) if OmegaConf.is_config(cfg.faults) else cfg.faults
    if not isinstance(specs, list) or not specs:
        raise ULocError("faults: give a list of faults, e.g. 'faults=[{kind: dead, anchor: 3}]' (uloc.data.faults)")
    faults = [Fault.parse(spec, seq.ranges.shape[2], f"faults[{i}]") for i, spec in enumerate(specs)]
    perturbed, report = apply(seq, faults, int(cfg.seed))
    write_mcd_csv(out, perturbed)
    heard = int((seq.ranges > 0).sum())
    meta = {"input": str(src), "seed": int(cfg.seed), "faults": specs, "changed": report, "heard_ranges": heard}
    out.with_name(out.name + ".faults.json").write_text(json.dumps(meta, indent=1) + "\n")
    for spec, r in zip(specs, report, strict=True):
        print(f"[uloc] {spec}: {r['ranges']:,} of {heard:,} heard ranges", flush=True)
    print(f"[uloc] perturbed {src.name} -> {out} (+ {out.name}.faults.json)", flush=True)
    return {f"perturb/{i}/{r['kind']}": float(r["ranges"]) for i, r in enumerate(report)}, {"sequence": perturbed}
