"""The uniform bin grid of each command dimension: the policy's action tokens and the expert's
commands are both on it (`cfg.sim.actions`: `n_bins` bins over each range).

Bin i decodes to `lo + i / (n - 1) * (hi - lo)`; a value encodes to the nearest bin, clipped to
the range.
"""

from __future__ import annotations

import math

from recoverfly.config.sim import ActionRanges


class BinGrid:
    """One action dimension quantised like the policy."""

    def __init__(self, lo: float, hi: float, n: int):
        self.lo, self.hi, self.n = float(lo), float(hi), int(n)
        self.step = (self.hi - self.lo) / (self.n - 1)

    def value(self, i: int) -> float:
        return self.lo + i / (self.n - 1) * (self.hi - self.lo)

    def nearest(self, v: float) -> int:
        return int(min(max(round((v - self.lo) / self.step), 0), self.n - 1))

    def around(self, v: float) -> list[int]:
        """The bins bracketing v (one or two), clipped to the range."""
        f = (v - self.lo) / self.step
        return sorted({int(min(max(math.floor(f), 0), self.n - 1)), int(min(max(math.ceil(f), 0), self.n - 1))})

    def on_grid(self, v: float) -> bool:
        return self.value(self.nearest(v)) == v


def command_grids(ranges: ActionRanges) -> tuple[BinGrid, BinGrid, BinGrid]:
    """The forward, vertical and yaw grids, in the command's order `(dx, dz, dpsi)`."""
    return (BinGrid(*ranges.forward, ranges.n_bins), BinGrid(*ranges.vertical, ranges.n_bins),
            BinGrid(*ranges.yaw, ranges.n_bins))
