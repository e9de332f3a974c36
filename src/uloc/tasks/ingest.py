"""``ingest``: MCD UWB bags + body poses -> packed CSV (see ``uloc.data.ingest``)."""

from __future__ import annotations

from omegaconf import OmegaConf

from uloc.data.ingest import ingest
from uloc.data.readers import read_mcd_csv


def ingest_task(cfg):
    plain = OmegaConf.to_container(cfg, resolve=True)
    summary = ingest(plain["bag"], plain["poses"], plain["out"], tag_topics=plain.get("tag_topics"),
                     anchor_ids=plain.get("anchor_ids"), anchor_roles=plain.get("anchor_roles", [1]),
                     n_anchors=int(plain.get("n_anchors", 10)), levers=plain.get("levers"),
                     bin_s=float(plain.get("bin_s", 0.05)))
    read_mcd_csv(plain["out"])  # what we wrote reads back with the project's reader
    print(f"[uloc] ingest -> {plain['out']}\n{summary.text()}", flush=True)
    return {"ingest/rows": float(summary.rows_written)}, {"summary": summary}
