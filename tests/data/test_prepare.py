"""prepare-data: long-tail counts, splits, determinism, no-op re-runs and refusing bad files."""

import json
import math
import os

import pytest

from recoverfly.config import load_config
from recoverfly.data import prepare as prep
from recoverfly.sim.records import SPLITS
from recoverfly.data.prepare import generate_split, load_dataset, prepare_data, split_counts
from recoverfly.errors import DataError, MissingPrerequisite
from recoverfly.sim.objects import TRAIN_CATEGORIES, UNSEEN_CATEGORIES


def _cfg(tmp_path, **over):
    base = {"data.scale": 0.005, "data.city_size_m": 400.0, "data.route_max_m": 320.0, "data.dir": str(tmp_path)}
    return load_config("tiny", {**base, **over})


def test_paper_counts_at_scale_1():
    cfg = load_config("paper")
    counts = split_counts(cfg.data)
    train = list(counts["train"].values())
    assert sum(train) == 7922
    assert sum(train[:11]) == 7611 and sum(train[11:]) == 311
    assert max(train) == 1545 == train[0]
    assert min(train[11:]) == 17 and max(train[11:]) == 59 and all(c < 100 for c in train[11:])
    assert train == sorted(train, reverse=True)  # long-tail order
    assert sum(counts["test-seen"].values()) == 1418
    assert sum(counts["test-unseen-map"].values()) == 958
    assert sum(counts["test-unseen-object"].values()) == 629
    assert set(counts["test-unseen-map"]) == {f"unseen-{j:02d}" for j in range(cfg.data.unseen_map_scenes)}
    assert not set(counts["test-unseen-map"]) & set(counts["train"])
    assert set(counts["test-seen"]) == set(counts["train"]) == set(counts["test-unseen-object"])


@pytest.mark.parametrize("scale", [0.001, 0.005, 0.05])
def test_small_scales_keep_every_scene_and_the_shape(scale):
    cfg = load_config("paper", {"data.scale": scale})
    train = list(split_counts(cfg.data)["train"].values())
    assert len(train) == 19 and min(train) >= 1
    assert train == sorted(train, reverse=True)
    assert train[0] == max(1, round(1545 * scale))
    for split, total in (("test-seen", 1418), ("test-unseen-map", 958), ("test-unseen-object", 629)):
        assert sum(split_counts(cfg.data)[split].values()) == max(1, round(total * scale))


def test_default_preset_trains_on_10_percent_and_tests_on_20_percent():
    counts = split_counts(load_config("default").data)
    assert {split: sum(c.values()) for split, c in counts.items()} == {
        "train": 791, "test-seen": 284, "test-unseen-map": 192, "test-unseen-object": 126, "val": 40}


@pytest.mark.parametrize("preset, scale, train, val", [("paper", 1.0, 7922, 396), ("paper", 0.1, 791, 40),
                                                       ("paper", 0.05, 397, 20), ("tiny", 0.01, 82, 4)])
def test_val_is_5_percent_of_train_over_the_training_scenes(preset, scale, train, val):
    counts = split_counts(load_config(preset, {"data.scale": scale}).data)
    assert (sum(counts["train"].values()), sum(counts["val"].values())) == (train, val)
    assert set(counts["val"]) <= set(counts["train"])


def test_start_heading_spread(tmp_path):
    """180 deg: any heading; a smaller spread points the drone within it of the target area."""
    def off_bearing(cfg):
        out = []
        for r in generate_split(cfg, "test-seen"):
            gx, gy, _ = r.reference_path[-1]
            bearing = math.atan2(gy - r.start.y, gx - r.start.x)
            out.append(abs(math.degrees(math.remainder(r.start.yaw - bearing, 2 * math.pi))))
        return out

    narrow = off_bearing(_cfg(tmp_path, **{"data.start_yaw_spread_deg": 20.0}))
    wide = off_bearing(_cfg(tmp_path))
    assert max(narrow) <= 20.0 + 1e-3
    assert max(wide) > 60.0


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    cfg = _cfg(root / "a")
    prepare_data(cfg, progress=False)
    return cfg, root


def test_splits_are_disjoint_and_match_the_manifest(built):
    cfg, _ = built
    ds = load_dataset(cfg)
    roles = ds.scene_roles()
    assert {r.scene for r in ds.split("train")} == {s for s, role in roles.items() if role == "train"}
    assert all(roles[r.scene] == "train" for r in ds.split("seen") + ds.split("unseen-object") + ds.split("val"))
    assert all(roles[r.scene] == "unseen-map" for r in ds.split("unseen-map"))
    for split in ("train", "test-seen", "test-unseen-map", "val"):
        for r in ds.split(split):
            assert r.split == split
            assert {r.target.category, *(d.category for d in r.distractors)} <= set(TRAIN_CATEGORIES)
    for r in ds.split("test-unseen-object"):
        assert r.target.category in UNSEEN_CATEGORIES
    counts = split_counts(cfg.data)
    assert ds.scene_counts("train") == counts["train"]
    m = ds.manifest
    for split in SPLITS:
        assert m["splits"][split]["count"] == len(ds.split(split)) == sum(counts[split].values())
        assert m["splits"][split]["easy"] == ds.difficulty_counts(split)["easy"]
    assert m["objects"]["unseen_categories"] == list(UNSEEN_CATEGORIES)
    assert len({r.id for s in SPLITS for r in ds.split(s)}) == sum(len(ds.split(s)) for s in SPLITS)


def test_deterministic_byte_identical(built, tmp_path):
    cfg, root = built
    other = prepare_data(_cfg(tmp_path / "b"), progress=False)
    for name in ["manifest.json", *(f"{s}.jsonl" for s in SPLITS)]:
        assert (root / "a" / name).read_bytes() == (other / name).read_bytes(), name
    # Another dataset seed gives other episodes.
    reseeded = generate_split(_cfg(tmp_path / "c", **{"data.seed": 1}), "test-unseen-map")
    assert reseeded != load_dataset(cfg).split("test-unseen-map")


def test_rerun_is_a_noop_and_force_rebuilds(built, monkeypatch):
    cfg, root = built
    path = root / "a" / "train.jsonl"
    before = path.stat().st_mtime_ns
    calls = []
    real = prep.generate_split
    monkeypatch.setattr(prep, "generate_split", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    assert prepare_data(cfg, progress=False) == root / "a"
    assert calls == [] and path.stat().st_mtime_ns == before
    prepare_data(cfg, force=True, progress=False)
    assert calls == list(SPLITS)
    assert path.stat().st_mtime_ns != before
    # no temporary leftovers (the hidden .a.lock stays: the directory's lock file)
    assert not [p for p in root.iterdir() if p.name.startswith(".") and p.name != ".a.lock"]
    load_dataset(cfg)


def test_easy_hard_split_is_about_55_percent():
    cfg = load_config("default")  # 2840 test-seen episodes at scale 0.1
    recs = generate_split(cfg, "test-seen")
    easy = sum(r.difficulty == "easy" for r in recs)
    assert len(recs) == 284
    assert abs(easy / len(recs) - 783 / 1418) < 0.03
    for r in recs:
        assert (r.reference_length <= cfg.data.easy_threshold_m) == (r.difficulty == "easy")
    assert max(r.reference_length for r in recs) > 350 and min(r.reference_length for r in recs) < 120


# -- refusing bad inputs -------------------------------------------------------------------

def _copy(built, tmp_path):
    cfg, root = built
    dst = tmp_path / "copy"
    dst.mkdir()
    for p in (root / "a").iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return _cfg(dst), dst


def test_missing_manifest(tmp_path):
    with pytest.raises(MissingPrerequisite, match="recoverfly prepare-data"):
        load_dataset(_cfg(tmp_path / "none"))


def test_other_config_refused(built):
    cfg, root = built
    other = cfg.with_overrides({"data.seed": 5})
    with pytest.raises(DataError, match="built with another config"):
        load_dataset(other)
    sim_other = cfg.with_overrides({"sim.drone_radius": 0.8})
    with pytest.raises(DataError, match="built with another config"):
        load_dataset(sim_other)


def test_missing_file_refused(built, tmp_path):
    cfg, dst = _copy(built, tmp_path)
    os.remove(dst / "test-seen.jsonl")
    with pytest.raises(DataError, match=r"test-seen\.jsonl: dataset file is missing"):
        load_dataset(cfg)


def test_truncated_file_refused(built, tmp_path):
    cfg, dst = _copy(built, tmp_path)
    path = dst / "train.jsonl"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"train\.jsonl: line \d+: (truncated|not valid JSON)"):
        load_dataset(cfg)
    # Whole lines cut off: valid JSON but fewer episodes than the manifest lists.
    lines = data.decode().splitlines(keepends=True)
    path.write_text("".join(lines[:3]))
    with pytest.raises(DataError, match=r"train\.jsonl: line 4: truncated"):
        load_dataset(cfg)


def test_hand_edited_file_refused(built, tmp_path):
    cfg, dst = _copy(built, tmp_path)
    path = dst / "test-unseen-map.jsonl"
    lines = path.read_text().splitlines()
    rec = json.loads(lines[1])
    rec["reference_length"] = rec["reference_length"] + 1.0  # still a valid record
    lines[1] = json.dumps(rec, sort_keys=True, separators=(",", ":"))
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"test-unseen-map\.jsonl: line 2: edited"):
        load_dataset(cfg)
    rec["difficulty"] = "medium"  # invalid record: the schema error names the field
    lines[1] = json.dumps(rec, sort_keys=True, separators=(",", ":"))
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"test-unseen-map\.jsonl: line 2: difficulty"):
        load_dataset(cfg)


# -- the validation split ----------------------------------------------------------------------

def test_val_tasks_are_not_training_tasks(built):
    cfg, _ = built
    ds = load_dataset(cfg)
    val = ds.split("val")
    assert val and {r.split for r in val} == {"val"}
    assert not {prep.task_key(r) for r in val} & {prep.task_key(r) for r in ds.split("train")}
    assert not {r.id for r in val} & {r.id for r in ds.split("train")}


def test_a_val_draw_that_repeats_an_excluded_task_is_drawn_again(built):
    cfg, _ = built
    first = load_dataset(cfg).split("val")
    again = generate_split(cfg, "val", exclude=frozenset(prep.task_key(r) for r in first))
    assert [r.id for r in again] == [r.id for r in first]
    assert not {prep.task_key(r) for r in again} & {prep.task_key(r) for r in first}


def test_the_val_split_left_every_other_file_byte_identical(tiny_run):
    """sha256 of the tiny preset's files written before the val split existed (generator v3)."""
    _, cfg = tiny_run
    before = {
        "train": "644735bf16005a2735ee74013e009e7b707a9d3e56075bed6995ee9ed8f8d402",
        "test-seen": "84a9c05af39b747ef84089102063ae4d7c3a3acbea1ac7184f7fac322e365e3b",
        "test-unseen-map": "7b1a8967efcfb4f231d411fad3eb0473f1a97fd2e25c2d6fbe331c26003180b4",
        "test-unseen-object": "f0d5cd1377089725047ea959e69f4eb48d88d7674582d0034575b0c604d9431d",
    }
    assert {s: prep._sha256(cfg.data_dir / f"{s}.jsonl") for s in before} == before
    assert load_dataset(cfg).manifest["splits"]["val"]["count"] == 4


def test_a_dataset_without_val_still_loads_and_prepare_data_adds_it(built, tmp_path):
    cfg, dst = _copy(built, tmp_path)
    manifest = json.loads((dst / "manifest.json").read_text())
    del manifest["splits"]["val"]
    (dst / "manifest.json").write_text(json.dumps(manifest))
    os.remove(dst / "val.jsonl")
    ds = load_dataset(cfg)  # a dataset written before val existed
    assert ds.split("seen") and "val" not in ds.episodes
    with pytest.raises(DataError, match="dataset has no val split; rerun prepare-data --force"):
        ds.split("val")
    train = (dst / "train.jsonl").read_bytes()
    prepare_data(cfg, progress=False)  # not up to date without val: written again, val added
    assert load_dataset(cfg).split("val") and (dst / "train.jsonl").read_bytes() == train


@pytest.mark.parametrize("force", [False, True])
def test_a_directory_that_is_not_a_dataset_is_never_replaced(tmp_path, force):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a recoverfly dataset .*notes.txt.*even with --force"):
        prepare_data(_cfg(out), force=force, progress=False)
    assert (out / "notes.txt").read_text() == "keep me" and [p.name for p in out.iterdir()] == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name != "mine" and p.name != ".mine.lock"]


def test_a_file_as_out_is_refused_and_kept(tmp_path):
    out = tmp_path / "file"
    out.write_text("keep me")
    with pytest.raises(DataError, match="is a file"):
        prepare_data(_cfg(out), progress=False)
    assert out.read_text() == "keep me"


def test_an_empty_directory_takes_the_dataset(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    prepare_data(_cfg(out), progress=False)
    load_dataset(_cfg(out))


def _damage_manifest(root, change):
    manifest = json.loads((root / "manifest.json").read_text())
    change(manifest)
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, message", [
    (lambda m: m["splits"]["train"].pop("sha256"), "split 'train': field 'sha256' is missing"),
    (lambda m: m["splits"]["train"].update(count="3"), "field 'count' is not a int"),
    (lambda m: m.update(splits=["train"]), "'splits' is a list, not a mapping"),
    (lambda m: m["splits"].update({"train": 7}), "split 'train': not a mapping"),
])
def test_a_damaged_manifest_entry_is_one_line(built, tmp_path, damage, message):
    import shutil

    cfg, root = built
    copy = tmp_path / "copy"
    shutil.copytree(root / "a", copy)
    _damage_manifest(copy, damage)
    with pytest.raises(DataError, match=message):
        load_dataset(_cfg(copy))


@pytest.mark.parametrize("name", ["train.jsonl", "manifest.json"])
def test_non_utf8_bytes_are_one_line(built, tmp_path, name):
    import shutil

    cfg, root = built
    copy = tmp_path / "copy"
    shutil.copytree(root / "a", copy)
    data = (copy / name).read_bytes()
    (copy / name).write_bytes(data[:40] + b"\xff\xfe" + data[42:])
    with pytest.raises(DataError, match=f"{name}.*(not UTF-8|not a valid manifest)"):
        load_dataset(_cfg(copy))


def test_test_split_sizes_leave_train_and_val_and_the_training_hashes_alone(built, tmp_path):
    """Training reads only train (and picks settings on val): runs that differ only in the test
    splits' sizes (`claims` vs `default`) share their initial policy and RL stages."""
    from recoverfly.rl.run_dir import pretrain_hash, stage_hash

    cfg, root = built
    bigger = _cfg(tmp_path / "big", **{"data.test_seen": cfg.data.test_seen * 2, "data.test_unseen_object": 7})
    other = prepare_data(bigger, progress=False)
    for name in ("train.jsonl", "val.jsonl"):
        assert (root / "a" / name).read_bytes() == (other / name).read_bytes(), name
    assert (root / "a" / "test-seen.jsonl").read_bytes() != (other / "test-seen.jsonl").read_bytes()
    assert pretrain_hash(bigger) == pretrain_hash(cfg) and stage_hash(bigger) == stage_hash(cfg)
    assert bigger.section_hash("data") != cfg.section_hash("data")  # evaluations still tell them apart
    moved = _cfg(tmp_path / "moved", **{"data.route_min_m": cfg.data.route_min_m + 1})
    assert pretrain_hash(moved) != pretrain_hash(cfg) and stage_hash(moved) != stage_hash(cfg)
