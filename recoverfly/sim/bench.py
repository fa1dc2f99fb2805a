"""`bench_env`: env steps/s (one env, one process, 2-worker VectorEnv) against the bare render.

The bare render is the two getCameraImage calls alone, replayed at every pose the env rendered
(steps and resets) right after each timed turn, in the last episode's world, so step/bare = env
time / bare render time. The VectorEnv runs as many slots as evaluation steps together
(`eval.num_envs`), split over the workers, and its baseline is the same slots stepped in one
process (`num_workers=0`): what the workers buy. Targets (printed, not asserted): step <= 1.25 x
bare render, 2 workers >= 1.7 x one process with the same envs. The ratio over one env alone is
printed too; it also carries the cost of many PyBullet clients in one process, measured as the
bare render of one pose on a worker's share of clients in turn over the same render on one
client (presumably the renderer's per-client data leaving the core's caches), which in-process
and worker envs pay alike.

The one env, the one process and the workers are timed in interleaved turns (5 of each), so a
slow spell of the machine falls on all three. The machine's own ceiling is measured in the same
run: as many independent processes as workers, each stepping its own env with no IPC at all,
started together. Their summed rate over one env's rate is what the cores give (shared caches,
memory bandwidth, SMT siblings); the VectorEnv cannot beat it, and `vector / ceiling` is the
share of it that the IPC keeps. The workers' busy share (time inside the envs over the wall
time) says how long they waited. The lockstep ceiling replays the VectorEnv's round trips with
a fixed busy-wait of one env step in place of the env: what the protocol alone allows, without
the envs' varying costs.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import time
from typing import Sequence

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EpisodeRecord
from recoverfly.sim.env import UavVlnEnv
from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene
from recoverfly.sim.vector import EnvFactory, VectorEnv

STEP_TARGET = 1.25
SCALING_TARGET = 1.7


def _random_action(rng: np.random.Generator) -> dict:
    """A cautious random command (short forward moves, small turns) so episodes last."""
    return {"command": np.array([rng.uniform(0.5, 3.0), rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4)],
                                np.float32), "land": 0, "invalid": 0}


def _cycle(episodes: Sequence[EpisodeRecord]):
    k = [0]

    def source(_slot: int) -> EpisodeRecord:
        ep = episodes[k[0] % len(episodes)]
        k[0] += 1
        return ep

    return source


class _OneEnv:
    """One env stepped with random commands, timed in turns, with the bare render of its poses."""

    def __init__(self, env_factory: EnvFactory, episodes):
        self.env = env_factory()
        self.rng = np.random.default_rng(0)
        self.source = _cycle(episodes)
        self._reset()
        for _ in range(20):  # warm-up (shape caches, first scene)
            if self._step():
                self._reset()
        self.steps = self.renders = 0
        self.elapsed = self.bare_s = 0.0

    def _reset(self) -> None:
        self.env.reset(options={"episode": self.source(0)})

    def _step(self) -> bool:
        _, _, te, tr, _ = self.env.step(_random_action(self.rng))
        return bool(te or tr)

    def run(self, seconds: float) -> None:
        """Step for `seconds`, then replay the bare render at the poses of this turn at once, so
        that each turn's step time and bare render time see the same state of the machine."""
        poses = []
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            done = self._step()
            poses.append(self.env.pose)
            self.steps += 1
            if done:
                self._reset()
                poses.append(self.env.pose)
        self.elapsed += time.perf_counter() - t0
        world = self.env.world  # the bare render in the last episode's world
        t1 = time.perf_counter()
        for pose in poses:
            world.bare_render(pose)
        self.bare_s += time.perf_counter() - t1
        self.renders += len(poses)

    def close(self) -> None:
        self.env.close()


class _Vector:
    """A VectorEnv stepped with random commands, timed in turns (its workers idle in between)."""

    def __init__(self, cfg, env_factory: EnvFactory, episodes, num_workers: int, num_envs: int):
        self.rng = np.random.default_rng(1)
        self.vec = VectorEnv(cfg, num_envs, num_workers, _cycle(episodes), env_factory=env_factory)
        self.vec.reset()
        for _ in range(10):
            self._step()
        self.vec.busy_seconds()  # from here on
        self.steps = 0
        self.elapsed = 0.0

    def _step(self) -> None:
        self.vec.step([_random_action(self.rng) for _ in range(self.vec.num_envs)])

    def run(self, seconds: float) -> None:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            self._step()
            self.steps += self.vec.num_envs
        self.elapsed += time.perf_counter() - t0

    def busy_shares(self) -> list[float]:
        return [b / self.elapsed for b in self.vec.busy_seconds()]

    def close(self) -> None:
        self.vec.close()


def _interleaved(runners, seconds: float, rounds: int = 5) -> None:
    """Run each runner for `seconds` in all, in turns of seconds / rounds, so that a slow spell
    of the machine falls on all of them and their ratios stay comparable."""
    for _ in range(rounds):
        for runner in runners:
            runner.run(seconds / rounds)


def _independent_worker(env_factory: EnvFactory, episodes, seconds, barrier, results) -> None:
    one = _OneEnv(env_factory, episodes)
    barrier.wait()  # all processes step at the same time
    one.run(seconds)
    results.put(one.steps / one.elapsed)
    one.close()


def _bench_independent(env_factory: EnvFactory, episodes, seconds, processes: int) -> float:
    """Summed steps/s of `processes` independent single-env processes running at once."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_independent_worker, args=(env_factory, episodes, seconds, barrier, results))
             for _ in range(processes)]
    for p in procs:
        p.start()
    rates = [results.get(timeout=120 + 4 * seconds) for _ in procs]
    for p in procs:
        p.join()
    return float(sum(rates))


def _bench_clients_render(env_factory: EnvFactory, episodes, clients: int, seconds: float) -> float:
    """Bare render of one pose on `clients` PyBullet clients in turn over the same on one client."""
    envs = [env_factory() for _ in range(clients)]
    try:
        for env in envs:
            env.reset(options={"episode": episodes[0]})
        pose = envs[0].pose

        def per_render(worlds) -> float:
            for w in worlds:  # warm-up
                w.bare_render(pose)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / 2:
                for w in worlds:
                    w.bare_render(pose)
                n += len(worlds)
            return (time.perf_counter() - t0) / n

        return per_render([e.world for e in envs]) / per_render([envs[0].world])
    finally:
        for env in envs:
            env.close()


def _bench_lockstep(cfg, num_workers: int, num_envs: int, step_s: float, seconds: float) -> float:
    """Steps/s of the lockstep VectorEnv when every env step costs exactly `step_s` (no env)."""
    with VectorEnv(cfg, num_envs, num_workers, lambda _slot: None) as vec:
        vec.spin(0.0)
        rounds = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            vec.spin(step_s)
            rounds += 1
        return rounds * num_envs / (time.perf_counter() - t0)


def bench_env(
    cfg: RecoverflyConfig,
    episodes: Sequence[EpisodeRecord] | None = None,
    seconds: float = 5.0,
    scene_lookup=None,
    object_builder=None,
    num_workers: int = 2,
    backend_factory=None,
) -> dict[str, float]:
    """Measure env throughput; without episodes, a synthetic 100-building city is used.
    `backend_factory` (default PyBullet's World) must offer `bare_render(pose)` too."""
    if not episodes:
        episodes = city_episodes(16)
        scene_lookup, object_builder = fixture_scene, fixture_object
    env_factory = functools.partial(UavVlnEnv, cfg, scene_lookup, object_builder, backend_factory=backend_factory)
    num_envs = max(num_workers, cfg.eval.num_envs)  # as many slots as evaluation steps together
    one = _OneEnv(env_factory, episodes)
    vector = _Vector(cfg, env_factory, episodes, num_workers, num_envs)
    inproc = _Vector(cfg, env_factory, episodes, 0, num_envs)
    try:
        _interleaved([one, vector, inproc], seconds)
        busy = vector.busy_shares()
    finally:
        for runner in (one, vector, inproc):
            runner.close()
    sps, step_s = one.steps / one.elapsed, one.elapsed / one.steps
    bare_s, ratio, renders_per_step = one.bare_s / one.renders, one.elapsed / one.bare_s, one.renders / one.steps
    vec_sps, inproc_sps = vector.steps / vector.elapsed, inproc.steps / inproc.elapsed
    share = -(-num_envs // num_workers)  # the slots of one worker
    clients_render = _bench_clients_render(env_factory, episodes, share, seconds)
    ceiling = _bench_independent(env_factory, episodes, seconds, num_workers)
    lockstep = _bench_lockstep(cfg, num_workers, num_envs, step_s, seconds)
    return {
        "image_size": cfg.sim.image_size,
        "single_steps_per_s": sps,
        "step_ms": step_s * 1e3,
        "bare_render_ms": bare_s * 1e3,
        "renders_per_step": renders_per_step,
        "step_over_render": ratio,
        "workers": num_workers,
        "vector_envs": num_envs,
        "worker_busy": busy,
        "vector_steps_per_s": vec_sps,
        "vector_over_single": vec_sps / sps,
        "inprocess_steps_per_s": inproc_sps,
        "inprocess_over_single": inproc_sps / sps,
        "vector_over_inprocess": vec_sps / inproc_sps,
        "worker_clients": share,
        "clients_render_over_one": clients_render,
        "independent_steps_per_s": ceiling,
        "ceiling_over_single": ceiling / sps,
        "vector_over_ceiling": vec_sps / ceiling,
        "lockstep_steps_per_s": lockstep,
        "lockstep_over_single": lockstep / sps,
    }


def format_bench(r: dict[str, float]) -> str:
    """Human-readable figures with the targets."""
    return "\n".join([
        f"image size            {r['image_size']} px",
        f"one env               {r['single_steps_per_s']:.0f} steps/s ({r['step_ms']:.2f} ms/step, "
        f"{r['renders_per_step']:.2f} renders/step incl. resets)",
        f"bare render           {r['bare_render_ms']:.2f} ms (front RGB-D + down RGB)",
        f"step / bare render    {r['step_over_render']:.2f}x (target <= {STEP_TARGET}x)",
        f"1 process             {r['vector_envs']} envs (eval.num_envs): {r['inprocess_steps_per_s']:.0f} steps/s "
        f"= {r['inprocess_over_single']:.2f}x one env",
        f"{r['workers']} workers             the same {r['vector_envs']} envs: {r['vector_steps_per_s']:.0f} steps/s "
        f"= {r['vector_over_inprocess']:.2f}x 1 process (target >= {SCALING_TARGET}x), "
        f"{r['vector_over_single']:.2f}x one env",
        f"many clients          a render on {r['worker_clients']} PyBullet clients in turn (one worker's share) costs "
        f"{r['clients_render_over_one']:.2f}x the same render on one client",
        f"worker busy share     {', '.join(f'{100 * b:.0f}%' for b in r['worker_busy'])} of the wall time inside "
        f"the envs (the rest: waiting for the slower worker, the pipe, the caller)",
        f"machine ceiling       {r['workers']} independent processes, no IPC: {r['independent_steps_per_s']:.0f} steps/s "
        f"= {r['ceiling_over_single']:.2f}x one env; the workers reach {100 * r['vector_over_ceiling']:.0f}% of it",
        f"lockstep ceiling      the same workers when every env step costs exactly one env's step time "
        f"(no env): {r['lockstep_over_single']:.2f}x one env (pipe round trips and scheduling)",
    ])


if __name__ == "__main__":  # python -m recoverfly.sim.bench
    from recoverfly.config import load_config

    print(format_bench(bench_env(load_config("tiny", {}), seconds=3.0)))
