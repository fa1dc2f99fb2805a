"""The gradient all-reduce under torchrun: one call per dtype, the per-tensor values bit for bit."""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from recoverfly.rl.distributed import DistContext


def _rank(rank: int, init_file: str, out: dict) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        gen = torch.Generator().manual_seed(rank)
        shapes = [(3, 5), (7,), (2, 2, 2), (1,)]
        params = [torch.nn.Parameter(torch.zeros(s)) for s in shapes] + [torch.nn.Parameter(torch.zeros(4))]
        for p in params[:-1]:
            p.grad = torch.randn(p.shape, generator=gen) * 1e3 + torch.rand(p.shape, generator=gen) * 1e-3
        params[-1].grad = None  # a parameter the loss did not reach keeps no gradient
        double = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
        double.grad = torch.randn(3, generator=gen, dtype=torch.float64)  # another dtype: its own buffer
        params.append(double)
        expected = []
        for p in params:
            if p.grad is None:
                expected.append(None)
                continue
            g = p.grad.clone()
            dist.all_reduce(g, op=dist.ReduceOp.SUM)
            expected.append(g / 2)
        calls = []
        real = dist.all_reduce
        dist.all_reduce = lambda t, *a, **k: (calls.append(t.numel()), real(t, *a, **k))[1]
        try:
            DistContext(rank=rank, world_size=2).all_reduce_grads(params)
        finally:
            dist.all_reduce = real
        out[rank] = {
            "calls": calls,
            "equal": all((e is None and p.grad is None) or (e is not None and torch.equal(e, p.grad) and e.dtype == p.grad.dtype)
                         for e, p in zip(expected, params, strict=True)),
            "grads": [None if p.grad is None else p.grad.tolist() for p in params],
        }
    finally:
        dist.destroy_process_group()


def test_gradients_are_averaged_in_one_call_per_dtype_with_the_per_tensor_values(tmp_path):
    out = mp.Manager().dict()
    mp.spawn(_rank, args=(str(tmp_path / "rendezvous"), out), nprocs=2, join=True)
    for rank in (0, 1):
        assert out[rank]["equal"]  # the per-tensor all-reduce's values, bit for bit
        assert sorted(out[rank]["calls"]) == [3, 15 + 7 + 8 + 1]  # one flat buffer per dtype
    assert out[0]["grads"] == out[1]["grads"]  # both ranks hold the average


def _joins(rank: int, init_file: str, out: dict) -> None:
    import atexit
    import os

    from recoverfly.rl import distributed

    registered = []
    atexit.register = registered.append  # this spawned process only: see what init_distributed registers
    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank))
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    ctx = distributed.init_distributed("cpu")  # joins the group already made: registers nothing
    out[rank] = {"world": ctx.world_size, "registered_when_joined": len(registered)}
    distributed.leave_process_group()
    out[rank] = {**out[rank], "left": not dist.is_initialized()}
    distributed.leave_process_group()  # again: a no-op


def _inits(rank: int, port: int, out: dict) -> None:
    import atexit
    import os

    from recoverfly.rl import distributed

    registered = []
    atexit.register = registered.append
    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    distributed.init_distributed("cpu")
    out[rank] = registered == [distributed.leave_process_group]
    registered[0]()
    out[rank] = out[rank] and not dist.is_initialized()


def test_a_rank_destroys_the_group_it_made_at_exit(tmp_path):
    import socket

    out = mp.Manager().dict()
    mp.spawn(_joins, args=(str(tmp_path / "rendezvous"), out), nprocs=2, join=True)
    assert all(out[r] == {"world": 2, "registered_when_joined": 0, "left": True} for r in (0, 1))
    with socket.socket() as sock:  # a free port for the env:// rendezvous torchrun would give
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    made = mp.Manager().dict()
    mp.spawn(_inits, args=(port, made), nprocs=2, join=True)
    assert made[0] and made[1]
