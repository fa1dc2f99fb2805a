"""Evaluation plays the `eval.*` episode rules, training envs the paper's; presets and hashes."""

import pytest

from recoverfly.config import RecoverflyConfig, load_config
from recoverfly.eval.agents import make_action
from recoverfly.eval.evaluate import protocol_hash
from recoverfly.eval.runner import run_jobs
from recoverfly.sim.testing import fixture_episode, fixture_object, fixture_scene
from recoverfly.sim.vector import VectorEnv

EPISODE = fixture_episode(target=(50.0, 0.0, 0.0), episode_id="far-stop")  # starts 51 m away


class LandFirstThenFly:
    """LAND at once (51 m out), then fly along +x and LAND again once at x >= 45 (11 m out)."""

    name = "land-first"

    def begin(self, slot, episode, seed):
        self.steps = 0

    def act(self, slots, observations):
        out = []
        for obs in observations:
            land = self.steps == 0 or obs["pose"][0] >= 45.0
            out.append(make_action((0.0 if land else 5.0, 0.0, 0.0), land=land))
            self.steps += 1
        return out


def _play(cfg, num_workers=0):
    lines = []
    factory = lambda cfg, **kw: VectorEnv(cfg, scene_lookup=fixture_scene, object_builder=fixture_object, **kw)
    run_jobs(cfg, LandFirstThenFly(), [(EPISODE, 1)], lines.append, num_workers=num_workers, env_factory=factory)
    return lines[0]


BASE = RecoverflyConfig().with_overrides({"sim.image_size": 16, "eval.start_jitter_m": 0.0})


@pytest.mark.parametrize("num_workers", [0, 1])
def test_evaluation_plays_traveluavs_far_stop_by_default(num_workers):
    line = _play(BASE, num_workers)
    # the first LAND is an early end; the flight goes on to the target, whose stop is no success
    assert (line["termination"], line["success"], line["oracle_success"], line["steps"]) == ("early_stop", False, True, 11)


def test_paper_rules_end_the_episode_at_the_far_stop():
    line = _play(BASE.with_overrides({"eval.far_stop": "end", "eval.away_rule": "paper"}))
    assert (line["termination"], line["success"], line["steps"]) == ("early_stop", False, 1)


def test_presets_and_protocol_hash():
    tiny, default, paper = (load_config(n) for n in ("tiny", "default", "paper"))
    assert (default.eval.far_stop, default.eval.away_rule) == ("continue", "traveluav")
    assert (tiny.eval.far_stop, tiny.eval.away_rule) == ("end", "paper")  # its published results
    assert (paper.eval.far_stop, paper.eval.away_rule) == ("continue", "traveluav")
    assert (BASE.eval.far_stop, BASE.eval.away_rule) == ("continue", "traveluav")
    hashes = {protocol_hash(default.with_overrides({"eval.far_stop": f, "eval.away_rule": a, "eval.osr_mode": o}))
              for f in ("end", "continue") for a in ("paper", "traveluav") for o in ("achieved", "commanded")}
    assert len(hashes) == 8  # every rule changes what an evaluation directory holds
    # the paper's rules leave the hash as it was before they were options (published evaluations stay valid)
    assert protocol_hash(tiny) == "425e1a571c41fe58"  # measured before this change
    assert protocol_hash(default.with_overrides({"eval.far_stop": "end", "eval.away_rule": "paper"})) == protocol_hash(tiny)
