"""Training-time augmentation of UWB range windows (issue 10's "range dropout, noise, NLOS bias").

Applied to a training batch in metres, before scaling, to the range columns only (the first
``range_inputs`` inputs, tag-major as the data modules build them); validation and test never
see it. Per heard range (a range of 0 m means "not heard"), independently per row:

* ``range_dropout``: probability that it is dropped (set to 0 m, "not heard"; with
  ``features=ranges+power`` its fps and rss columns are set to their training minimum, the
  "not heard" level, too): teaches the model to cope with anchors that drop out;
* ``range_noise``: standard deviation (m) of Gaussian noise added to it;
* ``nlos_prob`` / ``nlos_bias``: probability that it gets a positive bias drawn uniformly from
  [0, ``nlos_bias``] m, the sign of a non-line-of-sight range.

And per window and anchor (the anchor's ranges to every tag together), the faults of a site
(issue 49; ``uloc.data.faults`` injects the same faults into test files):

* ``anchor_dead``: probability that the anchor is silent for the whole window (a failed anchor):
  teaches the model that a missing anchor is no sign of where the vehicle is;
* ``anchor_bias`` / ``anchor_bias_max``: probability that every heard range of the anchor reads
  off by one constant drawn uniformly from [-``anchor_bias_max``, ``anchor_bias_max``] m (an
  antenna-delay miscalibration).

Written here because no library in our stack augments range vectors (torchvision / torchaudio
transforms are for images and audio).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass(frozen=True)
class RangeAugment:
    range_dropout: float = 0.0
    range_noise: float = 0.0
    nlos_prob: float = 0.0
    nlos_bias: float = 0.0
    anchor_dead: float = 0.0
    anchor_bias: float = 0.0
    anchor_bias_max: float = 0.0

    def __post_init__(self):
        for name in ("range_dropout", "nlos_prob", "anchor_dead", "anchor_bias"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {getattr(self, name)}")
        for name in ("range_noise", "nlos_bias", "anchor_bias_max"):
            if getattr(self, name) < 0:
                raise ValueError(f"augment.{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_options(cls, options: dict | None) -> RangeAugment:
        options = dict(options or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown augment option(s) {unknown}; known: {sorted(known)}")
        return cls(**{k: float(v) for k, v in options.items()})

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))

    def __call__(self, x: torch.Tensor, range_inputs: int, floor: torch.Tensor | None = None,
                 num_tags: int = 1) -> torch.Tensor:
        """x (B, S, D) unscaled, the first ``range_inputs`` columns ranges in metres, tag-major
        (``num_tags`` blocks of the same anchors) -> an augmented copy. With ``D == 3 *
        range_inputs`` the rest are fps then rss per range, and a dropped range's two power
        columns are set to ``floor`` (D,), their "not heard" level."""
        if range_inputs % num_tags:
            raise ValueError(f"range_inputs {range_inputs} is not a multiple of num_tags {num_tags}")
        x = x.clone()
        r = x[..., :range_inputs]  # a view: edits go into x
        heard = r > 0
        b, n_anchors = x.shape[0], range_inputs // num_tags

        def per_anchor(p):  # (B, 1, range_inputs): one draw per window and anchor, all tags alike
            return (torch.rand(b, 1, n_anchors, device=x.device) < p).repeat(1, 1, num_tags)

        if self.anchor_bias > 0 and self.anchor_bias_max > 0:
            offset = (torch.rand(b, 1, n_anchors, device=x.device, dtype=x.dtype) * 2 - 1) * self.anchor_bias_max
            r.add_(offset.repeat(1, 1, num_tags) * per_anchor(self.anchor_bias) * heard)
        if self.range_noise > 0:
            r.add_(torch.randn_like(r) * self.range_noise * heard)
        if self.nlos_prob > 0 and self.nlos_bias > 0:
            nlos = heard & (torch.rand_like(r) < self.nlos_prob)
            r.add_(torch.rand_like(r) * self.nlos_bias * nlos)
        r.clamp_(min=0.0)
        r.masked_fill_(heard & (r <= 0), 1e-3)  # noise never turns a heard range into "not heard"
        drop = torch.zeros_like(heard)
        if self.range_dropout > 0:
            drop |= heard & (torch.rand_like(r) < self.range_dropout)
        if self.anchor_dead > 0:
            drop |= heard & per_anchor(self.anchor_dead)
        if drop.any():
            r.masked_fill_(drop, 0.0)
            if x.shape[-1] == 3 * range_inputs and floor is not None:
                power = x[..., range_inputs:].view(*x.shape[:-1], 2, range_inputs)
                level = floor[range_inputs:].view(2, range_inputs).to(x.dtype)
                power.copy_(torch.where(drop.unsqueeze(-2), level, power))
        return x
