"""Config loading, overrides and the one-line errors users see."""

import pytest

from recoverfly.config import load_config, parse_overrides, preset_names
from recoverfly.errors import ConfigError


def test_presets_load_and_inherit():
    assert {"tiny", "default", "paper"} <= set(preset_names())
    tiny = load_config("tiny")
    default = load_config("default")
    paper = load_config("paper")
    assert tiny.preset == "tiny" and tiny.data.scale == 0.01
    # tiny inherits default's values it does not override
    assert tiny.eval.seeds == (1,) and tiny.ppo.value_lr == default.ppo.value_lr and tiny.bc.augment
    assert paper.policy.lora.r == 64 and paper.policy.lora.alpha == 128 and paper.policy.lora.dropout == 0.05
    assert paper.ppo.global_batch == 320 and paper.ppo.micro_batch == 8 and paper.kl.beta == 0.03
    assert paper.ppo.lr_schedule_unit == "optimizer_step" and paper.replay.scope == "scene"
    # default: the settings chosen on val (RLinf's semantics); tiny and quickstart keep the old
    # semantics of their published results (every 32 / 16 transitions a step, schedule per epoch)
    assert (default.ppo.rollout, default.ppo.rollout_batch, default.ppo.global_batch) == ("steps", 640, 32)
    assert default.ppo.lr_schedule_unit == "optimizer_step" and default.replay.scope == "scene"
    assert (default.eval.far_stop, default.eval.away_rule) == ("continue", "traveluav")
    assert default.run.train_seeds == [0, 1, 2] and default.eval.seeds == (1,)
    quick = load_config("quickstart")
    earlier = load_config("earlier_semantics")
    assert earlier.data == default.data and earlier.run == default.run  # the semantics alone
    for old in (tiny, quick, earlier):
        assert old.ppo.lr_schedule_unit == "epoch" and old.replay.scope == "pool" and old.ppo.rollout == "episodes"
        assert (old.eval.far_stop, old.eval.away_rule) == ("end", "paper")
    assert tiny.run.train_seeds is None and quick.run.train_seeds is None
    assert paper.ppo.gamma == 0.995 and paper.ppo.lam == 0.97 and paper.replay.eta == 0.2


def test_default_preset_is_default():
    assert load_config(None).preset == "default"


def test_run_dir_convention(tmp_path):
    cfg = load_config("tiny")
    assert str(cfg.run_dir) == "runs/tiny" and str(cfg.data_dir) == "runs/tiny/data"
    cfg = load_config("tiny", [f"run.dir={tmp_path}"])
    assert cfg.data_dir == tmp_path / "data"
    cfg = load_config("tiny", [f"run.dir={tmp_path}", "data.dir=/x/y"])
    assert str(cfg.data_dir) == "/x/y"


def test_overrides_are_typed():
    cfg = load_config("tiny", ["ppo.clip=0.1", "eval.seeds=[3,4]", "kl.enabled=false", "curriculum.stage2=null"])
    assert cfg.ppo.clip == 0.1 and cfg.eval.seeds == (3, 4) and cfg.kl.enabled is False
    assert cfg.curriculum.stage2 is None
    assert parse_overrides(["a.b=3"]) == {"a.b": 3}


@pytest.mark.parametrize(
    "override, expected",
    [
        (["ppo.clipp=0.1"], "did you mean 'ppo.clip'"),
        (["ppo.clip=3"], "ppo.clip = 3 is not allowed"),
        (["ppp.clip=0.1"], "did you mean 'ppo'"),
        (["ppo.level=word"], "ppo.level = 'word' is not allowed"),
        (["noequals"], "expected section.key=value"),
        (["ppo.clip.x=1"], "'ppo.clip' is not a section"),
        (["data.distractor_radius_m=[5,30]"], "data.distractor_radius_m must start beyond events.success_radius"),
        (["ppo.minibatch=8"], "'ppo.minibatch' was removed; use ppo.global_batch"),
        (["ppo.micro_batch=64"], "ppo.micro_batch (64) must not exceed ppo.global_batch"),
        (["data.route_max_m=200"], "data: route_max_m (200.0) must exceed easy_threshold_m (250.0)"),  # no hard route
        (["data.route_min_m=260"], "data: route_min_m (260.0) must not exceed easy_threshold_m"),  # no easy route
    ],
)
def test_bad_overrides_name_key_and_value(override, expected):
    with pytest.raises(ConfigError) as exc:
        load_config("tiny", override)
    message = str(exc.value)
    assert expected in message and "\n" not in message


def test_bad_preset_and_file(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        load_config("tinyy")
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo:\n  clipp: 0.3\n")
    with pytest.raises(ConfigError, match="unknown key 'ppo.clipp'.*did you mean 'clip'"):
        load_config(str(bad))
    bad.write_text("ppo:\n  minibatch: 8\n")  # a key of the old batch semantics names its replacement
    with pytest.raises(ConfigError, match="'ppo.minibatch' was removed; use ppo.global_batch .* ppo.rollout_batch"):
        load_config(str(bad))
    bad.write_text("ppo: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(str(bad))


def test_yaml_file_with_base(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("base: tiny\nppo:\n  clip: 0.15\n")
    cfg = load_config(str(f))
    assert cfg.preset == "mine" and cfg.ppo.clip == 0.15 and cfg.data.scale == 0.01


def test_section_hash_tracks_only_named_sections():
    a = load_config("tiny")
    b = load_config("tiny", ["ppo.clip=0.1"])
    assert a.section_hash("data") == b.section_hash("data")
    assert a.section_hash("ppo") != b.section_hash("ppo")


def test_section_hash_ignores_locations_and_speed_settings():
    a = load_config("tiny")
    b = load_config("tiny", ["run.dir=/elsewhere", "data.dir=/x", "run.threads=1", "run.num_workers=2", "run.jobs=2"])
    assert a.section_hash("run", "data") == b.section_hash("run", "data")
    assert a.section_hash("run") != load_config("tiny", ["run.seed=3"]).section_hash("run")
