from __future__ import annotations

import lightning as L
import numpy as np
import torch


class WindowCollector(L.Callback):
    """Collects what ``test_step`` returns for each test batch (per window: ``seq``, ``end``,
    ``pred``, ``target`` and, with a Gaussian head, ``var``; positions in metres) into one array
    per key, every rank's windows gathered and put in window order under DDP. The task that runs
    ``trainer.test`` reads :attr:`rows` and turns them into the one result type
    (:class:`uloc.evaluation.estimates.Estimates`); nothing is kept on the model."""

    def __init__(self):
        self._rows: list[dict[str, torch.Tensor]] = []
        self.rows: dict[str, np.ndarray] = {}

    def on_test_epoch_start(self, trainer, pl_module):
        self._rows, self.rows = [], {}

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        if outputs:
            self._rows.append({k: v.detach().cpu() for k, v in outputs.items()})

    def on_test_epoch_end(self, trainer, pl_module):
        rows = self._rows
        if trainer.world_size > 1:  # every rank scored a disjoint shard: gather all windows, in order
            shards = [None] * trainer.world_size
            torch.distributed.all_gather_object(shards, rows)
            rows = [r for shard in shards for r in shard]
            if rows:
                end = torch.cat([r["end"] for r in rows])
                order = torch.argsort(end)
                rows = [{k: torch.cat([r[k] for r in rows])[order] for k in rows[0]}]
        self.rows = {k: torch.cat([r[k] for r in rows]).numpy() for k in rows[0]} if rows else {}
        self._rows = []
