"""`VectorEnv`: N `UavVlnEnv` slots stepped together, in-process or in worker processes.

Same-step auto-reset: when slot i's episode ends, `infos[i]` carries `final_observation`,
`final_info` and `episode` (the finished record's id and summary) and the returned observation
is the first one of the slot's next episode from `episode_source(i)` (or None: the slot idles).

Workers (`num_workers > 0`) are 'spawn' processes, each holding a contiguous share of the
slots and talking over a pipe; the camera images come back through shared memory
(`ObsBuffer`). A worker that dies is restarted and each episode it was running is put back
where it was by replaying the actions taken so far (the sim is deterministic, as `restore`
uses on resume); the command it died in is then sent again. A crash is invisible in the
results: every observation, reward and info equals those of the run without it.

Pipeline stages (`groups`, RLinf's `rollout.pipeline_stage_num`): the slots split into
contiguous groups, each served by backends of its own (the workers split over the groups; a
group left without a worker steps in-process), so `step_async(group A)` can run in A's workers
while the caller decodes group B's actions. Which slots step together, and in which order,
depends only on the groups, never on the worker count or on timing: results stay
deterministic and in-process == workers.

Shared workers (`shared_workers`): every worker holds a share of every group instead, so it
has group B's step queued behind A's and never waits while the caller acts. An episode that
ends in a step of a backend with another group's step queued is not reset at once (the reset
would wait behind that step): its reset rides on the slot's next command, and the slot sits
out one turn. The order of work still depends on the groups alone, and each episode's result
is the lockstep's (the sim is deterministic), but the slots' turns are not the lockstep's,
which a rollout's fixed steps per slot would see: this is for evaluation.

Each slot's env comes from `env_factory()` (default: a `UavVlnEnv` over PyBullet with the given
scene lookup, object builder and episode rules), so the same vector runs any simulator backend.
The slots of one backend share one `WorldPool` (`run.idle_worlds`): a slot moving to a scene
that another slot of its process left takes that world instead of building one.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import time
import traceback
from typing import Any, Callable

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EpisodeRecord
from recoverfly.sim.events import PAPER_RULES, EpisodeRules
from recoverfly.sim.env import UavVlnEnv
from recoverfly.sim.obs_buffer import ObsBuffer
from recoverfly.sim.world_pool import WorldPool

EpisodeSource = Callable[[int], EpisodeRecord | None]
EnvFactory = Callable[[], UavVlnEnv]  # picklable (a module-level function or a partial of one) for workers
POLL_S = 0.05


class WorkerCrashed(RuntimeError):
    """A worker kept dying: its episodes could not be re-run within the restart limit."""


class EnvWorkerError(RuntimeError):
    """An env raised inside a worker (a bug or bad input, not a crash): not retried."""


def _serve(envs: dict, cmd: str, payload: dict) -> dict:
    if cmd == "reset":
        return {s: envs[s].reset(options={"episode": ep}) for s, ep in payload.items()}
    if cmd == "step":
        return {s: envs[s].step(a) for s, a in payload.items()}
    if cmd == "advance":  # a step, or the reset a step's auto-reset left for later (`shared_workers`)
        return {s: envs[s].reset(options={"episode": a}) if kind == "reset" else envs[s].step(a)
                for s, (kind, a) in payload.items()}
    if cmd == "replay":  # reset, then re-apply the actions taken so far: the episode's state again
        return {s: _replay(envs[s], ep, actions) for s, (ep, actions) in payload.items()}
    if cmd == "trace":  # fixed action sequences, every observation along the way
        return {s: [_trace(envs[s], ep, actions, keys) for ep, actions in jobs] for s, (jobs, keys) in payload.items()}
    if cmd == "spin":  # busy-wait, no env: the benchmark's lockstep round trip at a fixed cost
        for s, seconds in payload.items():
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                pass
        return {s: None for s in payload}
    raise ValueError(f"unknown worker command {cmd!r}")


def _replay(env, episode: EpisodeRecord, actions: list) -> tuple[dict, dict]:
    obs, info = env.reset(options={"episode": episode})
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            raise ValueError(f"replaying episode {episode.id}: it ended after {len(actions)} actions or fewer")
    return obs, info


def _trace(env, episode: EpisodeRecord, actions: list, keys: tuple[str, ...]) -> list[dict]:
    """The observations (only `keys`) after the reset and after each action, up to the step that
    ends the episode (its observation left out) or the last action."""
    obs, _ = env.reset(options={"episode": episode})
    out = [{k: obs[k] for k in keys}]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
        out.append({k: obs[k] for k in keys})
    return out


class _Server:
    """One backend's envs, answering commands, and the time spent inside them: `busy` returns
    the seconds served since the last `busy` (what `bench env` compares with the wall time)."""

    def __init__(self, env_factory: EnvFactory, slots):
        self.envs = {s: env_factory() for s in slots}
        self.pool = _shared_pool(self.envs.values())
        self.busy_s = 0.0

    def __call__(self, cmd: str, payload: dict):
        if cmd == "busy":
            out, self.busy_s = self.busy_s, 0.0
            return out
        t0 = time.perf_counter()
        try:
            return _serve(self.envs, cmd, payload)
        finally:
            self.busy_s += time.perf_counter() - t0

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.pool.close()


def _shared_pool(envs) -> WorldPool:
    """One pool for the slots of a backend, `run.idle_worlds` worlds big (an env of another kind,
    without `share_worlds`, keeps its worlds to itself)."""
    sharing = [env for env in envs if hasattr(env, "share_worlds")]
    pool = WorldPool(sharing[0].cfg.run.idle_worlds if sharing else 0)
    for env in sharing:
        env.share_worlds(pool)
    return pool


def _worker_main(conn, env_factory: EnvFactory, slots, buffer: ObsBuffer) -> None:
    server = _Server(env_factory, slots)
    try:
        while True:
            cmd, payload = conn.recv()
            if cmd == "close":
                break
            try:
                conn.send(("ok", buffer.pack(cmd, server(cmd, payload))))
            except Exception as exc:  # report, keep serving
                conn.send(("err", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        server.close()


class _InProcess:
    """Envs in this process; never crashes, so it is never restarted."""

    def __init__(self, env_factory: EnvFactory, slots):
        self.slots = slots
        self.server = _Server(env_factory, slots)
        self._result: dict | None = None

    def submit(self, cmd: str, payload: dict) -> None:
        self._result = self.server(cmd, payload)

    def collect(self) -> dict:
        out, self._result = self._result, None
        return out

    def close(self) -> None:
        self.server.close()


class _Process:
    """One worker process and its pipe; `collect` raises ConnectionError if the worker died."""

    def __init__(self, ctx, env_factory: EnvFactory, slots, image_size: int):
        self.slots = slots
        self.buffer = ObsBuffer(ctx, image_size, slots)  # outlives restarts
        self._ctx, self._env_factory = ctx, env_factory
        self._cmds: list[str] = []  # the commands in flight, oldest first (their replies come in order)
        self._start()

    def _start(self) -> None:
        self.conn, child = self._ctx.Pipe()
        self.proc = self._ctx.Process(target=_worker_main, args=(child, self._env_factory, self.slots, self.buffer),
                                      daemon=True)
        self.proc.start()
        child.close()  # so the parent sees EOF when the worker dies

    def restart(self) -> None:
        self.close(timeout=0.5)
        self._cmds = []
        self._start()

    def submit(self, cmd: str, payload: dict) -> None:
        self._cmds.append(cmd)
        try:
            self.conn.send((cmd, payload))
        except (BrokenPipeError, ConnectionError, OSError) as exc:
            raise ConnectionError("worker pipe closed") from exc

    def collect(self) -> dict:
        try:
            while not self.conn.poll(POLL_S):
                if not self.proc.is_alive():
                    raise ConnectionError(f"worker exited with code {self.proc.exitcode}")
            status, out = self.conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as exc:
            raise ConnectionError("worker died") from exc
        cmd = self._cmds.pop(0)
        if status == "err":
            raise EnvWorkerError(out)
        return self.buffer.unpack(cmd, out)

    def close(self, timeout: float = 5.0) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send(("close", None))
            except (BrokenPipeError, ConnectionError, OSError):
                pass
            self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout)
        self.conn.close()


def episode_summary(episode: EpisodeRecord, info: dict, terminated: bool) -> dict[str, Any]:
    """What a finished episode reports: the evaluation and rollout code read these keys."""
    return {
        "id": episode.id,
        "success": bool(info["success"]),
        "oracle_success": bool(info["oracle_success"]),
        "steps": int(info["step"]),
        "path_length": float(info["path_length"]),
        "distance": float(info["distance"]),
        "termination": info["event"] if terminated else "timeout",
    }


class _StepResult:
    """The five per-slot outputs of `VectorEnv.step`, filled backend by backend."""

    def __init__(self, n: int):
        self.obs: list[dict | None] = [None] * n
        self.rewards = np.zeros(n, np.float32)
        self.term = np.zeros(n, bool)
        self.trunc = np.zeros(n, bool)
        self.infos: list[dict] = [{} for _ in range(n)]


class VectorEnv:
    """N env slots with same-step auto-reset; see the module docstring."""

    def __init__(
        self,
        cfg: RecoverflyConfig,
        num_envs: int,
        num_workers: int = 0,
        episode_source: EpisodeSource | None = None,
        scene_lookup=None,
        object_builder=None,
        start_method: str = "spawn",
        max_restarts: int = 3,
        rules: EpisodeRules = PAPER_RULES,
        env_factory: EnvFactory | None = None,
        groups: int = 1,
        shared_workers: bool = False,
    ):
        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        if groups < 1:
            raise ValueError("groups must be at least 1")
        if episode_source is None:
            raise ValueError("VectorEnv needs an episode_source(slot) -> EpisodeRecord | None")
        self.num_envs = num_envs
        self.episode_source = episode_source
        self.max_restarts = max_restarts
        self.episodes: list[EpisodeRecord | None] = [None] * num_envs
        self._actions: list[list] = [[] for _ in range(num_envs)]  # each slot's episode so far
        self.restarts = 0
        if env_factory is None:
            env_factory = functools.partial(UavVlnEnv, cfg, scene_lookup, object_builder, rules=rules)
        elif scene_lookup is not None or object_builder is not None or rules != PAPER_RULES:
            raise ValueError("pass scene_lookup, object_builder and rules to the env_factory, not to VectorEnv")
        # contiguous slot groups (pipeline stages); backends never span two groups
        self.groups = [list(map(int, g)) for g in np.array_split(np.arange(num_envs), min(groups, num_envs))]
        workers = [len(w) for w in np.array_split(np.arange(max(0, num_workers)), len(self.groups))]
        ctx = mp.get_context(start_method) if num_workers > 0 else None
        self._backends = []
        self.shared_workers = shared_workers and num_workers > 0 and len(self.groups) > 1
        if self.shared_workers:  # every worker holds a share of every group
            n = min(num_workers, min(len(g) for g in self.groups))
            shares = [np.array_split(np.array(g), n) for g in self.groups]
            for w in range(n):
                slots = sorted(int(s) for share in shares for s in share[w])
                self._backends.append(_Process(ctx, env_factory, slots, cfg.sim.image_size))
            workers = []
        for group, n_workers in zip(self.groups, workers):
            if n_workers == 0:
                self._backends.append(_InProcess(env_factory, group))
                continue
            for share in np.array_split(np.array(group), min(n_workers, len(group))):
                self._backends.append(_Process(ctx, env_factory, list(map(int, share)), cfg.sim.image_size))
        self._owner = {s: b for b, be in enumerate(self._backends) for s in be.slots}
        # step_async's parts by backend, whether each was sent, and the command, oldest first
        self._inflight: list[tuple[dict[int, dict[int, Any]], dict[int, bool], str]] = []
        self._deferred: dict[int, EpisodeRecord] = {}  # slots whose next episode's reset rides on their next step

    # -- the round trip with crash recovery -------------------------------------------------
    def _by_backend(self, payload: dict[int, Any]) -> dict[int, dict[int, Any]]:
        """Split a per-slot payload by owning backend, in slot order (backends own ascending
        contiguous slot ranges, so backend order is slot order too)."""
        parts: dict[int, dict[int, Any]] = {}
        for s in sorted(payload):
            parts.setdefault(self._owner[s], {})[s] = payload[s]
        return parts

    def _send(self, b: int, cmd: str, part: dict[int, Any]) -> bool:
        try:
            self._backends[b].submit(cmd, part)
            return True
        except ConnectionError:
            return False

    def _send_all(self, cmd: str, payload: dict[int, Any]) -> tuple[dict[int, dict[int, Any]], dict[int, bool]]:
        """Send `cmd` for the given slots to all their backends at once: the parts by backend
        (in slot order) and whether each was sent (False: that backend's pipe is closed)."""
        parts = self._by_backend(payload)
        return parts, {b: self._send(b, cmd, part) for b, part in parts.items()}

    def _receive(self, b: int, sent: bool, cmd: str, part: dict[int, Any]) -> dict[int, Any]:
        """Backend b's results of `cmd`; if it crashed, it is restarted, its active episodes are
        replayed to where they were before `cmd`, and `cmd` is sent again, then the backend's
        later commands in flight (`shared_workers`), in their order: the replay put their
        slots back to where they were before them too."""
        be = self._backends[b]
        if sent:
            try:
                return be.collect()
            except ConnectionError:
                pass
        for _ in range(self.max_restarts):
            self.restarts += 1
            be.restart()
            flights = {s: (self.episodes[s], list(self._actions[s])) for s in be.slots if self.episodes[s] is not None}
            try:
                if flights:
                    be.submit("replay", flights)
                    be.collect()
                be.submit(cmd, part)
                for later_parts, later_sent, later_cmd in self._inflight:
                    if b in later_parts:
                        be.submit(later_cmd, later_parts[b])
                        later_sent[b] = True
                return be.collect()
            except ConnectionError:
                continue
        raise WorkerCrashed(f"env worker for slots {be.slots} died {self.max_restarts} times in a row")

    def _run(self, cmd: str, payload: dict[int, Any]) -> dict[int, Any]:
        """Send `cmd` for the given slots to their backends at once and gather the results."""
        self._check_idle(cmd)
        parts, sent = self._send_all(cmd, payload)
        results: dict[int, Any] = {}
        for b, part in parts.items():
            results.update(self._receive(b, sent[b], cmd, part))
        return results

    def _check_idle(self, what: str) -> None:
        if self._inflight:
            raise RuntimeError(f"{what}: a step is in flight (step_wait first)")

    # -- API -------------------------------------------------------------------------------
    def spin(self, seconds_per_slot: float) -> None:
        """One lockstep round trip in which every slot costs exactly `seconds_per_slot` of
        worker CPU: separates the IPC and scheduling cost from the envs' own cost."""
        self._run("spin", {i: seconds_per_slot for i in range(self.num_envs)})

    def busy_seconds(self) -> list[float]:
        """Seconds each backend spent inside its envs since the last call: the rest of the wall
        time a worker waited (for the slower worker, the pipe, the caller)."""
        out = []
        for be in self._backends:
            be.submit("busy", {})
            out.append(float(be.collect()))
        return out

    def reset(self) -> list[dict | None]:
        """Ask `episode_source` for every slot and reset; None for an idle slot."""
        self._check_idle("reset")
        self._deferred = {}
        self.episodes = [self.episode_source(i) for i in range(self.num_envs)]
        self._actions = [[] for _ in range(self.num_envs)]
        results = self._run("reset", {i: ep for i, ep in enumerate(self.episodes) if ep is not None})
        return [results[i][0] if i in results else None for i in range(self.num_envs)]

    def restore(self, flights: dict[int, tuple[EpisodeRecord, list]]) -> list[dict | None]:
        """Put each given slot back into its episode after the actions taken so far (the sim is
        deterministic, so re-applying them reproduces the state); the other slots idle. Returns
        the slots' current observations, as `reset` does."""
        self._check_idle("restore")
        self._deferred = {}
        self.episodes = [flights[i][0] if i in flights else None for i in range(self.num_envs)]
        self._actions = [list(flights[i][1]) if i in flights else [] for i in range(self.num_envs)]
        results = self._run("replay", dict(flights))
        return [results[i][0] if i in results else None for i in range(self.num_envs)]

    def trace(self, jobs: list[tuple[EpisodeRecord, list]], keys: tuple[str, ...], costs: list[float] | None = None,
              per_slot: int = 4, progress: Callable[[int], None] | None = None) -> list[list[dict]]:
        """For each (episode, actions) job, `_trace`'s observations (the `keys` of each), in job order.

        Jobs go out in rounds of `per_slot` per slot, each round's jobs placed on the least loaded
        slot by `costs` (longest first), so the workers finish a round together. A job's result
        depends only on the job (the sim is deterministic), never on its slot or the worker
        count. A worker that dies is restarted and its jobs sent again. `progress(n)` is called
        with the number of jobs each round finished. Running episodes are dropped."""
        self._check_idle("trace")
        self._deferred = {}
        self.episodes = [None] * self.num_envs
        costs = list(costs) if costs is not None else [1.0 + len(a) for _, a in jobs]
        results: list[list[dict] | None] = [None] * len(jobs)
        size = self.num_envs * per_slot
        for start in range(0, len(jobs), size):
            todo = list(range(start, min(start + size, len(jobs))))
            for _ in range(self.max_restarts + 1):
                load = {s: 0.0 for s in range(self.num_envs)}
                placed: dict[int, list[int]] = {s: [] for s in range(self.num_envs)}
                for j in sorted(todo, key=lambda j: (-costs[j], j)):
                    slot = min(load, key=lambda s: (load[s], s))
                    load[slot] += costs[j]
                    placed[slot].append(j)
                payload = {s: ([jobs[j] for j in js], keys) for s, js in placed.items() if js}
                got = self._run("trace", payload)  # a crashed worker is restarted and asked again
                for s, js in placed.items():
                    if js and s in got:
                        for j, res in zip(js, got[s], strict=True):
                            results[j] = res
                todo = [j for j in todo if results[j] is None]
                if not todo:
                    break
            else:
                raise WorkerCrashed(f"env workers kept dying while tracing {len(todo)} episodes")
            if progress:
                progress(min(start + size, len(jobs)) - start)
        return results  # type: ignore[return-value]

    def step(self, actions: list[Any]):
        """Step every active slot; returns (obs, rewards, terminated, truncated, infos).

        Backends are collected in slot order and each one's finished slots are reset as soon as
        its own step results are in, so a worker's resets overlap the other workers' steps
        instead of waiting for the slowest one; `episode_source` is still called in slot order."""
        if len(actions) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} actions, got {len(actions)}")
        self.step_async({i: a for i, a in enumerate(actions) if self.episodes[i] is not None})
        return self.step_wait()

    def step_async(self, actions: dict[int, Any], group: list[int] | None = None) -> None:
        """Send one step for the given slots (each running an episode, each with an action, none
        on a backend whose last step is still in flight) without waiting; `step_wait` returns it.

        With `shared_workers` a backend may hold a step of each group, and the resets left for
        later (see `step_wait`) of `group`'s slots (all, if None) ride on this command."""
        busy = {b for parts, _, _ in self._inflight for b in parts}
        flying = {s for parts, _, _ in self._inflight for part in parts.values() for s in part}
        for i, a in actions.items():
            if self.episodes[i] is None:
                raise ValueError(f"slot {i} runs no episode but got an action")
            if a is None:
                raise ValueError(f"slot {i} runs an episode but got no action")
            if i in self._deferred:
                raise ValueError(f"slot {i} waits for its next episode's reset: it has no observation to act on")
            if i in flying or (self._owner[i] in busy and not self.shared_workers):
                raise ValueError(f"slot {i}'s backend has a step in flight: step_wait for it first")
        if not self.shared_workers:
            self._inflight.append((*self._send_all("step", dict(actions)), "step"))
            return
        payload = {i: ("step", a) for i, a in actions.items()}
        for i in [s for s in self._deferred if group is None or s in group]:
            payload[i] = ("reset", self._deferred.pop(i))
        self._inflight.append((*self._send_all("advance", payload), "advance"))

    def resets_pending(self, slots: list[int]) -> bool:
        """Whether any of `slots` waits for its next episode's reset (`shared_workers`)."""
        return any(s in self._deferred for s in slots)

    def step_wait(self):
        """The oldest `step_async`'s results: (obs, rewards, terminated, truncated, infos), each
        of length num_envs, filled for that step's slots only (finished slots auto-reset)."""
        if not self._inflight:
            raise RuntimeError("step_wait without a step in flight")
        parts, sent, cmd = self._inflight.pop(0)
        out = _StepResult(self.num_envs)
        resets: dict[int, tuple[dict[int, EpisodeRecord], bool]] = {}
        later = {b for later_parts, _, _ in self._inflight for b in later_parts}
        for b, part in parts.items():
            results = self._receive(b, sent[b], cmd, part)
            if cmd == "advance":
                for i in [i for i in results if part[i][0] == "reset"]:
                    out.obs[i], info = results.pop(i)
                    out.infos[i] = {"reset_info": info}
                part = {i: part[i][1] for i in results}
            pending = self._finish(results, part, out)
            if pending and b in later:  # a step of another group is queued before a reset would be:
                self._deferred.update(pending)  # the reset rides on the slot's next command
            elif pending:
                resets[b] = (pending, self._send(b, "reset", pending))
        for b, (pending, ok) in resets.items():
            for i, (o, info) in self._receive(b, ok, "reset", pending).items():
                out.obs[i] = o
                out.infos[i]["reset_info"] = info
        return out.obs, out.rewards, out.term, out.trunc, out.infos

    def run_groups(self, act: Callable[[int, list[int]], tuple[dict[int, Any], Any] | None],
                   take: Callable[[Any, tuple], None]) -> float:
        """Step the groups in alternation until none has a step to send; returns the seconds
        spent sending and waiting for steps.

        For each group in turn: its step in flight is taken in (`take(token, step results)`),
        then `act(group, its slots)` gives the next step's actions and a token for `take`, or
        None when the group has nothing to step. A group's step runs in its workers while the
        caller acts for the next group; with one group this is the lockstep loop. The order of
        calls depends on the groups alone, so callers stay deterministic."""
        inflight: dict[int, Any] = {}
        env_s = 0.0
        while True:
            for g, members in enumerate(self.groups):
                if g in inflight:
                    t0 = time.perf_counter()
                    result = self.step_wait()
                    env_s += time.perf_counter() - t0
                    take(inflight.pop(g), result)
                nxt = act(g, members)
                if nxt is None and not self.resets_pending(members):
                    continue
                actions, inflight[g] = nxt if nxt is not None else ({}, None)  # None: resets only
                t0 = time.perf_counter()
                self.step_async(actions, members)
                env_s += time.perf_counter() - t0
            if not inflight:
                return env_s

    def _finish(self, results: dict[int, Any], actions: dict[int, Any], out: "_StepResult") -> dict[int, EpisodeRecord]:
        """Record one backend's step results; returns the next episodes of its finished slots."""
        pending: dict[int, EpisodeRecord] = {}
        for i in sorted(results):
            o, r, te, tr, info = results[i]
            out.obs[i], out.rewards[i], out.term[i], out.trunc[i], out.infos[i] = o, r, te, tr, dict(info)
            self._actions[i].append(actions[i])  # what a restarted worker replays
            if te or tr:
                ep = self.episodes[i]
                out.infos[i]["final_observation"] = o
                out.infos[i]["final_info"] = info
                out.infos[i]["episode"] = episode_summary(ep, info, bool(te))
                nxt = self.episode_source(i)
                self.episodes[i] = nxt
                self._actions[i] = []
                out.obs[i] = None
                if nxt is not None:
                    pending[i] = nxt
        return pending

    def close(self) -> None:
        for be in self._backends:
            be.close()
        self._backends = []

    def __enter__(self) -> "VectorEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
