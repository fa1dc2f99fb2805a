"""The action grammar: one codec between continuous commands and action-token sequences.

A step's action is `[forward bin] [vertical bin] [yaw bin] ([LAND]) EOS`. Each dimension is
quantised on `sim/bins.py`'s grid (`n_bins` uniform bins over its `cfg.sim.actions` range, the
expert's grid too): bin i decodes to `min + i / (n_bins - 1) * (max - min)`, encoding picks the
nearest bin. The same object gives
the per-position sets of allowed tokens (used to mask sampling, log-probs and `generate()`)
and the decision mask the PPO trainer uses.

Decision mask: positions 0..3 (three bins, then LAND-or-EOS). Position 4 (the EOS forced
after LAND) has a single allowed token, so its probability is identically 1, its ratio is
identically 1 and it carries no decision: it is NOT in the mask.

Token ids: the grammar is built over *action indices* 0..A-1 (A = 3 * n_bins + 2, ordered
forward bins, vertical bins, yaw bins, LAND, EOS). `bind(token_ids)` maps them to vocabulary
ids; every public method speaks vocabulary ids of the bound grammar (the unbound grammar uses
the action indices themselves).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from recoverfly.config.sim import ActionRanges
from recoverfly.sim.bins import command_grids

K_MAX = 5  # forward, vertical, yaw, LAND|EOS, EOS-after-LAND
DECISION_POSITIONS = (0, 1, 2, 3)
DIMENSIONS = ("forward", "vertical", "yaw")
LAND_TOKEN = "<act_land>"


def bin_token(dim: str, i: int) -> str:
    """Text form of one bin token, e.g. `<act_vertical_049>`."""
    return f"<act_{dim}_{i:03d}>"


class ActionGrammar:
    """Command <-> tokens, validity, allowed ids per position, decision mask."""

    def __init__(self, ranges: ActionRanges, token_ids: Sequence[int] | None = None) -> None:
        self.ranges = ranges
        self.n_bins = int(ranges.n_bins)
        self.lows = np.array([ranges.forward[0], ranges.vertical[0], ranges.yaw[0]], dtype=np.float64)
        self.highs = np.array([ranges.forward[1], ranges.vertical[1], ranges.yaw[1]], dtype=np.float64)
        self.grids = command_grids(ranges)
        n_actions = 3 * self.n_bins + 2
        ids = list(range(n_actions)) if token_ids is None else [int(t) for t in token_ids]
        if len(ids) != n_actions or len(set(ids)) != n_actions:
            raise ValueError(f"token_ids must be {n_actions} distinct ids, got {len(ids)} ({len(set(ids))} distinct)")
        self.token_ids: tuple[int, ...] = tuple(ids)
        self._index = {t: i for i, t in enumerate(ids)}
        self.land_id = ids[3 * self.n_bins]
        self.eos_id = ids[3 * self.n_bins + 1]

    # -- vocabulary ---------------------------------------------------------------------
    @property
    def num_actions(self) -> int:
        """A: size of the union of action tokens (3 * n_bins + 2)."""
        return len(self.token_ids)

    def new_token_strings(self) -> list[str]:
        """The tokens a tokenizer must add (bins and LAND; EOS is the tokenizer's own)."""
        return [bin_token(d, i) for d in DIMENSIONS for i in range(self.n_bins)] + [LAND_TOKEN]

    def bind(self, token_ids: Sequence[int]) -> "ActionGrammar":
        """The same grammar speaking vocabulary ids (order of `new_token_strings()` + EOS)."""
        return ActionGrammar(self.ranges, token_ids)

    def bin_ids(self, dim: int) -> tuple[int, ...]:
        return self.token_ids[dim * self.n_bins : (dim + 1) * self.n_bins]

    # -- allowed sets -------------------------------------------------------------------
    def allowed_ids(self, position: int, prefix: Sequence[int] = ()) -> tuple[int, ...]:
        """Vocabulary ids allowed at `position` after `prefix`; () once the sequence has ended."""
        if position < 3:
            return self.bin_ids(position)
        if position == 3:
            return (self.land_id, self.eos_id)
        if position == 4 and len(prefix) >= 4 and int(prefix[3]) == self.land_id:
            return (self.eos_id,)
        return ()

    def position_masks(self) -> torch.Tensor:
        """Bool[K, A] over action indices: allowed set per position (position 4 assumes LAND)."""
        masks = torch.zeros(K_MAX, self.num_actions, dtype=torch.bool)
        for k in range(3):
            masks[k, k * self.n_bins : (k + 1) * self.n_bins] = True
        masks[3, 3 * self.n_bins :] = True
        masks[4, 3 * self.n_bins + 1] = True
        return masks

    def action_index(self, tokens: torch.Tensor) -> torch.Tensor:
        """Vocabulary ids -> action indices (-1 for ids outside the action vocabulary)."""
        match = tokens.unsqueeze(-1) == torch.tensor(self.token_ids, device=tokens.device)
        return torch.where(match.any(-1), match.long().argmax(-1), torch.full_like(tokens, -1))

    # -- codec --------------------------------------------------------------------------
    def encode_bins(self, command: Sequence[float]) -> tuple[int, int, int]:
        """Nearest bin per dimension, after clipping to the range."""
        c = np.asarray(command, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"command must be finite, got {c.tolist()}")
        f, v, y = (grid.nearest(float(x)) for grid, x in zip(self.grids, c))
        return f, v, y

    def decode_bins(self, bins: Sequence[int]) -> np.ndarray:
        """Bin indices -> float32[3] command."""
        b = np.asarray(bins).reshape(3)
        return np.array([grid.value(int(i)) for grid, i in zip(self.grids, b)], dtype=np.float64).astype(np.float32)

    def encode(self, command: Sequence[float], land: bool = False) -> list[int]:
        """Command (+ LAND flag) -> the full token sequence, EOS included."""
        bins = self.encode_bins(command)
        ids = [self.bin_ids(d)[b] for d, b in enumerate(bins)]
        return ids + ([self.land_id, self.eos_id] if land else [self.eos_id])

    def encode_padded(self, command: Sequence[float], land: bool, pad_id: int) -> tuple[list[int], list[bool]]:
        """Tokens padded to K with `pad_id`, and the decision mask."""
        ids = self.encode(command, land)
        return ids + [pad_id] * (K_MAX - len(ids)), self.decision_mask(ids)

    def parse(self, tokens: Sequence[int]) -> tuple[tuple[int, int, int], bool] | None:
        """(bins, land) of a grammatical sequence, None otherwise. Tokens after EOS are ignored."""
        seq = _as_ints(tokens)[:K_MAX]
        if len(seq) < 4:
            return None
        bins = []
        for d in range(3):
            i = self._index.get(seq[d], -1) - d * self.n_bins
            if not 0 <= i < self.n_bins:
                return None
            bins.append(i)
        if seq[3] == self.eos_id:
            return (bins[0], bins[1], bins[2]), False
        if seq[3] == self.land_id and len(seq) >= 5 and seq[4] == self.eos_id:
            return (bins[0], bins[1], bins[2]), True
        return None

    def is_valid(self, tokens: Sequence[int]) -> bool:
        return self.parse(tokens) is not None

    def noop_command(self) -> np.ndarray:
        """The safe no-op (0, 0, 0), clipped into the ranges."""
        return np.clip(np.zeros(3), self.lows, self.highs).astype(np.float32)

    def decode(self, tokens: Sequence[int]) -> dict[str, Any]:
        """Tokens -> env action `{"command", "land", "invalid"}`; unparseable -> no-op, invalid=1."""
        parsed = self.parse(tokens)
        if parsed is None:
            return {"command": self.noop_command(), "land": 0, "invalid": 1}
        bins, land = parsed
        return {"command": self.decode_bins(bins), "land": int(land), "invalid": 0}

    def decision_mask(self, tokens: Sequence[int]) -> list[bool]:
        """m_{t,k}: True at the decision positions 0..3 of a realised sequence (forced EOS excluded)."""
        n = min(len(tokens), 4)
        return [k < n for k in range(K_MAX)]

    # -- persistence --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "forward": list(self.ranges.forward),
            "vertical": list(self.ranges.vertical),
            "yaw": list(self.ranges.yaw),
            "n_bins": self.n_bins,
            "k_max": K_MAX,
            "decision_positions": list(DECISION_POSITIONS),
            "token_ids": list(self.token_ids),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ActionGrammar":
        ranges = ActionRanges(
            forward=tuple(data["forward"]), vertical=tuple(data["vertical"]), yaw=tuple(data["yaw"]),
            n_bins=int(data["n_bins"]),
        )
        return cls(ranges, data.get("token_ids"))

    def same_codec(self, other: "ActionGrammar") -> bool:
        """Same ranges and bins (token ids aside)."""
        return self.n_bins == other.n_bins and np.array_equal(self.lows, other.lows) and np.array_equal(self.highs, other.highs)


def _as_ints(tokens: Any) -> list[int]:
    """Any sequence / array / tensor of token ids -> a flat list of Python ints."""
    if isinstance(tokens, torch.Tensor):
        return [int(t) for t in tokens.reshape(-1).tolist()]
    if isinstance(tokens, np.ndarray):
        return [int(t) for t in tokens.reshape(-1).tolist()]
    return [int(t) for t in tokens]
