"""Config of the generated TravelUAV-like dataset and of evaluation."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from recoverfly.config.base import Section

# One long tail consistent with every total the paper states (the paper's Appendix A.1, "Dataset").
PAPER_COMMON_COUNTS = (1545, 1232, 1010, 842, 710, 596, 520, 413, 330, 243, 170)
PAPER_RARE_COUNTS = (59, 52, 45, 40, 36, 31, 31, 17)


class DataConfig(Section):
    """Counts, splits and scene geometry of the dataset that `prepare-data` generates."""

    dir: str | None = Field(None, description="dataset directory; default RUN_DIR/data")
    seed: int = 0
    scale: float = Field(1.0, gt=0, le=1, description="shrinks every count, keeping the long tail")
    common_counts: tuple[int, ...] = PAPER_COMMON_COUNTS
    rare_counts: tuple[int, ...] = PAPER_RARE_COUNTS
    test_seen: int = Field(1418, ge=1)
    test_unseen_map: int = Field(958, ge=1)
    test_unseen_object: int = Field(629, ge=1)
    unseen_map_scenes: int = Field(4, ge=1, description="scenes used only by test-unseen-map")
    easy_threshold_m: float = Field(250.0, gt=0, description="easy if reference path <= this")
    city_size_m: float = Field(600.0, gt=50, description="side of the square city")
    route_min_m: float = Field(40.0, gt=0)
    route_max_m: float = Field(450.0, gt=0)
    expert_grid_m: float = Field(2.0, gt=0, description="cell size of the expert's planning grid")
    expert_margin_m: float = Field(1.5, ge=0, description="clearance the expert keeps beyond the drone radius")
    cruise_altitude_m: tuple[float, float] = Field((12.0, 50.0), description="start/cruise altitude range")
    land_altitude_m: tuple[float, float] = Field((8.0, 12.0), description="altitude of the expert's LAND")
    land_offset_m: tuple[float, float] = Field((4.0, 8.0), description="horizontal LAND offset from the target")
    start_yaw_spread_deg: float = Field(
        180.0, ge=0, le=180, description="start heading: the bearing to the target +- up to this (180: any heading)")
    distractors: tuple[int, int] = Field((2, 4), description="distractor count range per episode")
    distractor_radius_m: tuple[float, float] = Field(
        (26.0, 45.0), description="distractor distance from the target: beyond the success radius (events."
                                  "success_radius), so landing by the wrong object fails and the description matters")
    # Easy share per split: the paper's test splits (783/1418, 561/958, 209/629); train like test-seen.
    easy_fraction: tuple[float, float, float, float] = Field(
        (0.5522, 0.5522, 0.5856, 0.3323), description="easy share of train, test-seen, test-unseen-map, test-unseen-object"
    )

    @model_validator(mode="after")
    def _routes(self) -> "DataConfig":
        if self.route_min_m >= self.route_max_m:
            raise ValueError("route_min_m must be below route_max_m")
        if any(f < 1 for f in self.easy_fraction) and self.route_max_m <= self.easy_threshold_m:
            raise ValueError(f"route_max_m ({self.route_max_m}) must exceed easy_threshold_m ({self.easy_threshold_m}): "
                             "hard episodes are longer than the threshold (or set every easy_fraction to 1)")
        if any(f > 0 for f in self.easy_fraction) and self.route_min_m > self.easy_threshold_m:
            raise ValueError(f"route_min_m ({self.route_min_m}) must not exceed easy_threshold_m ({self.easy_threshold_m}): "
                             "easy episodes are at most the threshold long")
        for name in ("cruise_altitude_m", "land_altitude_m", "land_offset_m", "distractors", "distractor_radius_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be a range 0 <= min <= max, got {lo}, {hi}")
        if any(not 0 <= f <= 1 for f in self.easy_fraction):
            raise ValueError("easy_fraction values must lie in [0, 1]")
        return self


class EvalConfig(Section):
    """Closed-loop evaluation protocol (TravelUAV metrics)."""

    seeds: tuple[int, ...] = Field((1, 42, 12345), min_length=1, description="evaluation seeds (at least one)")
    split: Literal["seen", "unseen-map", "unseen-object", "val", "all"] = Field(
        "all", description="'all': the three test splits; 'val': the validation split (tasks of the training "
                           "scenes, disjoint from train), for choosing settings without the test splits")
    max_episodes: int | None = Field(None, ge=1, description="cap per split, for quick looks")
    osr_mode: Literal["achieved", "commanded"] = Field(
        "achieved", description="oracle success at the positions reached (AerialVLA) or at the commanded "
                                "end points (TravelUAV's waypoints); they differ only on a blocked move")
    # Episode rules (sim/events.py): the code default is TravelUAV's closed-loop evaluation;
    # training always plays the paper's events. `tiny` and `default` keep the paper's rules,
    # with which their published results were measured.
    far_stop: Literal["continue", "end"] = Field(
        "continue", description="a stop outside the success radius: 'continue' (TravelUAV) rules out a later "
                                "success and the flight goes on until a stop after oracle success, a collision "
                                "or the step limit; 'end' (the paper's early_stop / stuck events) ends it")
    away_rule: Literal["traveluav", "paper"] = Field(
        "traveluav", description="'traveluav': the last events.away_steps distances (the start's included) never "
                                 "decrease, hovering too: recorded as a collision; 'paper': the distance grows "
                                 "events.away_steps steps in a row: the away event")
    save_trajectories: bool = Field(
        False, description='keep each episode\'s positions in episodes.jsonl: "trajectory": [[x, y, z], ...], '
                           "the start then one per step (the report's qualitative-trajectory figure)")
    greedy: bool = True
    temperature: float = Field(1.0, gt=0)
    num_envs: int = Field(8, ge=1, description="episodes stepped together (batched policy)")
    pipeline_stages: int = Field(
        2, ge=1, description="slot groups stepped in alternation: one group's env step runs in its workers while "
        "the policy acts for the next; a batching choice like num_envs (each episode's result is its own)")
    pipeline_workers: Literal["own", "shared"] = Field(
        "own", description="with pipeline stages and env workers: each stage steps in workers of its own (RLinf's "
        "layout), or every worker steps a share of every stage, one after the other, so the workers step while "
        "the policy acts (`VectorEnv.shared_workers`); shared without workers is the lockstep")
    threads: int | None = Field(
        None, ge=1, description="torch threads of the policy while an evaluation plays; None: run.threads, or 1 "
        "with shared workers (they fill the other cores while it acts)")
    fixed_command: tuple[float, float, float] = (2.5, 0.0, 0.0)
    start_jitter_m: float = Field(0.5, ge=0, description="each seed shifts the start by up to this")
