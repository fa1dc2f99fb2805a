"""Compute accounting for the benchmarks: FLOPs counted by torch, the machine's fp32 matmul
peak measured in the same process, and peak resident memory.

A benchmark divides the FLOPs it counted by the seconds it timed and by the peak measured here
with the same thread count, so "share of peak" compares like with like on any machine.
"""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, register_flop_formula, sdpa_backward_flop_count, sdpa_flop_count


def _register_cpu_attention() -> None:
    """torch counts the CUDA attention kernels only; the CPU one is the same arithmetic."""
    aten = torch.ops.aten
    fwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    bwd = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)
    from torch.utils.flop_counter import flop_registry

    if fwd is not None and fwd.default not in flop_registry:
        @register_flop_formula(fwd)
        def _fwd(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
            return sdpa_flop_count(query_shape, key_shape, value_shape)

    if bwd is not None and bwd.default not in flop_registry:
        @register_flop_formula(bwd)
        def _bwd(grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
            return sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


_register_cpu_attention()


def count_flops(fn: Callable[[], Any]) -> tuple[int, Any]:
    """(FLOPs of the matmuls, convolutions and attention `fn` runs, forward and backward; its result)."""
    with FlopCounterMode(display=False) as counter:
        result = fn()
    return int(counter.get_total_flops()), result


def matmul_peak(shapes: Sequence[tuple[int, int, int]] = ((1024, 1024, 1024),), seconds: float = 0.3) -> dict[str, Any]:
    """fp32 matmul FLOP/s at each (m, k, n) with the current thread count: the best of repeated
    runs of about `seconds` each (the least disturbed on a shared machine); `peak` is the largest."""
    rows = {}
    gen = torch.Generator().manual_seed(0)
    for m, k, n in shapes:
        a, b = torch.randn(m, k, generator=gen), torch.randn(k, n, generator=gen)
        out = torch.empty(m, n)
        torch.mm(a, b, out=out)
        reps, best = 1, float("inf")
        end = time.perf_counter() + seconds
        while time.perf_counter() < end or best == float("inf"):
            t0 = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b, out=out)
            dt = (time.perf_counter() - t0) / reps
            best = min(best, dt)
            if dt * reps < 0.01:
                reps *= 2
        rows[f"{m}x{k}x{n}"] = 2.0 * m * k * n / best
    return {"threads": torch.get_num_threads(), "flops_per_s": rows, "peak": max(rows.values())}


def peak_rss_mib() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child (MiB)."""
    scale = 1.0 / 1024 if sys.platform != "darwin" else 1.0 / 2**20  # ru_maxrss: KiB on Linux, bytes on macOS
    return {"self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale,
            "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * scale}
