"""`ObsBuffer`: the camera images of a worker's slots in shared memory instead of the pipe.

A worker writes each observation's images into its slot's place in a block of shared memory
and sends the rest of the result (prompt, pose, rewards, infos) over the pipe; the parent copies
the images back out as soon as the reply is in, before it sends the worker anything else, so
the worker never overwrites images the parent has not read. The arrays the caller gets are
byte-identical to the env's own; only the pickling and the pipe traffic go (8 slots of 64 px
images are 320 KB a step, written through a 64 KB pipe buffer in turns).
"""

from __future__ import annotations

from typing import Any

import numpy as np

COMMANDS = ("reset", "step", "replay", "advance")  # the commands whose results carry observations (first element)


def image_layout(image_size: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The image keys of `UavVlnEnv`'s observation, with their shape and dtype."""
    n = image_size
    return {
        "front_rgb": ((n, n, 3), np.dtype(np.uint8)),
        "down_rgb": ((n, n, 3), np.dtype(np.uint8)),
        "front_depth": ((n, n), np.dtype(np.float32)),
    }


class ObsBuffer:
    """Per-slot image arrays over one shared block; made by the parent, passed to the worker."""

    def __init__(self, ctx, image_size: int, slots: list[int]):
        self.layout = image_layout(image_size)
        self.slot_bytes = sum(int(np.prod(shape)) * dt.itemsize for shape, dt in self.layout.values())
        self.slots = list(slots)
        self._raw = ctx.RawArray("B", max(1, self.slot_bytes * len(self.slots)))
        self._views: dict[int, dict[str, np.ndarray]] | None = None

    def __getstate__(self) -> dict:  # the views are rebuilt in the worker
        state = dict(self.__dict__)
        state["_views"] = None
        return state

    def _arrays(self) -> dict[int, dict[str, np.ndarray]]:
        if self._views is None:
            block = np.frombuffer(self._raw, dtype=np.uint8)
            views: dict[int, dict[str, np.ndarray]] = {}
            for k, slot in enumerate(self.slots):
                at = k * self.slot_bytes
                views[slot] = {}
                for key, (shape, dt) in self.layout.items():
                    size = int(np.prod(shape)) * dt.itemsize
                    views[slot][key] = block[at:at + size].view(dt).reshape(shape)
                    at += size
            self._views = views
        return self._views

    def pack(self, cmd: str, results: dict[int, Any]) -> dict[int, Any]:
        """Worker side: move the images of each result's observation into the buffer. An array
        that does not fit the layout (another shape or dtype) stays in the message."""
        if cmd not in COMMANDS:
            return results
        views = self._arrays()
        out = {}
        for slot, res in results.items():
            obs = dict(res[0])
            for key, (shape, dt) in self.layout.items():
                arr = obs.get(key)
                if isinstance(arr, np.ndarray) and arr.shape == shape and arr.dtype == dt:
                    views[slot][key][...] = arr
                    obs[key] = _InBuffer
            out[slot] = (obs, *res[1:])
        return out

    def unpack(self, cmd: str, results: dict[int, Any]) -> dict[int, Any]:
        """Parent side: put copies of the buffered images back into the observations."""
        if cmd not in COMMANDS:
            return results
        views = self._arrays()
        for slot, res in results.items():
            obs = res[0]
            for key, value in obs.items():
                if value is _InBuffer:
                    obs[key] = views[slot][key].copy()
        return results


class _InBuffer:
    """Marker for an image that travels in the shared buffer (a class: pickles by reference)."""
