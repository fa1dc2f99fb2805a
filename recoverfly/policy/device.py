"""Where and in which precision the policy runs: `run.device`, `run.dtype`, torchrun's LOCAL_RANK.

Pure decisions (which device string, which backend, which autocast dtype) are plain functions,
so the CUDA branches are tested on a CPU-only machine; only `check_device` asks torch.

`run.dtype: bfloat16` stores the backbone in bf16 (a 7B model in 14 GB) and, on CUDA,
runs every forward under `torch.autocast(bfloat16)`; the action logits, log-probs, the KL and
the value head stay in fp32 (`VlaPolicy.action_logits` / `value` cast), and peft keeps the
LoRA weights in fp32 (its `autocast_adapter_dtype`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from recoverfly.errors import ConfigError

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set for the duration (None: left as they are), then put back:
    an evaluation inside a study must not change the threads of the training after it."""
    before = torch.get_num_threads()
    if threads and threads != before:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def torch_dtype(name: str) -> torch.dtype:
    return DTYPES[name]


def is_cuda(device: str | torch.device) -> bool:
    return torch.device(device).type == "cuda"


def check_device(device: str) -> str:
    """`run.device` as given, or one line naming why it cannot be used here."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"run.device = {device!r} is not allowed: not a torch device (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"run.device = {device!r} is not allowed: no CUDA device is available here")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"run.device = {device!r} is not allowed: this machine has {torch.cuda.device_count()} GPU(s)")
    return device


def rank_device(device: str, local_rank: int) -> str:
    """Under torchrun: a CUDA run puts each rank on the GPU of its LOCAL_RANK; CPU stays CPU."""
    return f"cuda:{local_rank}" if is_cuda(device) else device


def process_group_backend(device: str) -> str:
    return "nccl" if is_cuda(device) else "gloo"


def autocast_dtype(device: str | torch.device, dtype: str) -> torch.dtype | None:
    """The autocast dtype of a forward: bf16 on CUDA with `run.dtype: bfloat16`, else none."""
    return torch.bfloat16 if dtype == "bfloat16" and is_cuda(device) else None


@contextlib.contextmanager
def precision(device: str | torch.device, dtype: str) -> Iterator[None]:
    """Autocast for the duration when `autocast_dtype` says so; otherwise nothing changes."""
    target = autocast_dtype(device, dtype)
    if target is None:
        yield
        return
    with torch.autocast(device_type=torch.device(device).type, dtype=target):
        yield


def memory_report(model: torch.nn.Module, device: str | torch.device) -> dict[str, float | int | None]:
    """Parameter count, trainable share and peak memory so far (GiB on CUDA, None on CPU)."""
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    peak = torch.cuda.max_memory_allocated(torch.device(device)) / 2**30 if is_cuda(device) else None
    return {"parameters": total, "trainable": trainable, "trainable_share": trainable / max(1, total),
            "peak_memory_gib": peak}


def format_memory_report(report: dict[str, float | int | None]) -> str:
    peak = report["peak_memory_gib"]
    return (f"policy: {report['parameters'] / 1e6:.2f} M parameters, {100 * report['trainable_share']:.2f}% trainable, "
            f"peak memory {'n/a (CPU)' if peak is None else f'{peak:.2f} GiB'}")
