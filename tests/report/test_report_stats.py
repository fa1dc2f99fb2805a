"""Intervals, paired differences and claims in the report: rendering, verdicts, figures."""

import csv
import io

from rich.console import Console

from recoverfly.report import claims, figures
from recoverfly.report.build import report, trajectory_cases
from recoverfly.report.log_fields import log_value
from recoverfly.report.render import to_csv, to_latex, to_markdown, to_rich
from recoverfly.report.tables import Cell, Column, Comparison, Entry, Row, Table, comparison_table
from report_runs import SPLIT_FILES, episodes, write_eval, write_stage
from recoverfly.eval.metrics import aggregate


def ci_table():
    t = Table("t", "T", [Column("m", "Method", align="left"), Column("sr", "SR", signed=True)])
    t.rows.append(Row([Cell("A"), Cell(6.1, ci=(-1.25, 12.0), p=0.0004)]))
    t.rows.append(Row([Cell("B"), Cell(2.0, std=0.5)]))
    return t


def test_intervals_and_p_values_in_every_format():
    t = ci_table()
    assert "| A | +6.10 [-1.25, +12.00] p < 0.001 |" in to_markdown(t)
    assert "| B | +2.00 ± 0.50 |" in to_markdown(t)
    assert r"+6.10 [-1.25, +12.00] p \textless{} 0.001" in to_latex(t)
    rows = list(csv.DictReader(io.StringIO(to_csv(t))))
    assert rows[0]["SR ci_low"] == "-1.25" and rows[0]["SR ci_high"] == "12" and rows[0]["SR p"] == "0.0004"
    assert rows[1]["SR std"] == "0.5" and rows[1]["SR ci_low"] == ""
    console = Console(record=True, width=120)
    console.print(to_rich(t))
    assert "[-1.25, +12.00] p < 0.001" in console.export_text()


def entry(name, pattern, seeds=("0",)):
    runs = {s: episodes(lambda si, i, seed, s=s: pattern(si, i, seed, s)) for s in seeds}
    metrics = aggregate(next(iter(runs.values())))
    return Entry(name, metrics, name, episodes=runs, name=name)


def test_comparison_table_keys_and_training_seeds_in_its_note():
    base = entry("init", lambda si, i, seed, s: i == 0)
    new = entry("final", lambda si, i, seed, s: i < 3, seeds=("0", "1"))
    t = comparison_table("d", "D", [Comparison("final − init", new, base)], ("SR", "NE"))
    sr = t.estimates["final-init/seen/full/SR"]
    assert sr["mean"] == 50.0 and sr["low"] <= 50.0 <= sr["high"] and set(sr["seed_means"]) == {"0", "1"}
    assert t.estimates["final-init/avg/full/NE"]["mean"] < 0  # NE falls where tasks succeed
    assert "training seeds 0, 1 (final)" in t.notes[-1] and "permutation_type='samples'" in t.notes[-1]
    lonely = comparison_table("d", "D", [Comparison("x", Entry("no eps", base.metrics, "src"), base)])
    assert lonely.rows[0].cells[1].value is None and "no episode results for no eps" in lonely.rows[0].note


def test_claim_verdicts_follow_the_intervals_only():
    up, down, covers = ({"mean": m, "low": lo, "high": hi} for m, lo, hi in ((5, 1, 9), (-5, -9, -1), (3, -1, 7)))
    evidence = {"ppo_differences": {"token-sequence/avg/full/SR": up},
                "ablations_differences": {"id2-id1/seen/full/SR": up, "id2-id1/unseen-map/full/SR": covers,
                                          "id3-id2/unseen-map/full/SR": down},
                "stage_logs": {"": [[{"update": 1, "budget_share": 0.1}, {"update": 2, "budget_share": 0.16}],
                                    [{"update": 1, "budget_share": 0.15}]]},
                "init_episodes": {"run": episodes(lambda si, i, seed: False)}}
    t = claims.claims_table(evidence)
    verdicts = {r.cells[0].value: r.cells[3].value for r in t.rows}
    assert verdicts["Token-level PPO beats sequence-level PPO"] == claims.REPRODUCED
    assert verdicts["Failure replay alone redistributes success across splits"] == claims.UNRESOLVED
    assert verdicts["The reference KL helps on unseen maps"] == claims.CONTRADICTED
    assert verdicts["The two-stage curriculum beats uniform sampling and the original distribution"] == claims.NOT_MEASURED
    assert verdicts["About 30% of the training set is played (fresh + replays)"] == claims.REPRODUCED  # 16% + 15%
    assert verdicts["Collisions dominate the failures"] == claims.REPRODUCED  # every failure is a collision
    assert t.estimates["collision_share"]["mean"] == 100.0 and round(t.estimates["budget_share"]["mean"], 6) == 31.0


def test_log_fields_read_flat_and_namespaced_names():
    assert log_value({"success_rate": 0.5}, "success_rate") == 0.5
    assert log_value({"rollout/success_rate": 0.25, "success_rate": 0.5}, "success_rate") == 0.25
    assert log_value({}, "kl_ref") is None
    assert figures.curve_series([[{"update": 2, "entropy": 1.0}, {"update": 1}]], "entropy")[1] == 1.0


def with_trajectories(results, offset):
    for r in results:
        r["trajectory"] = [[0.0, 0.0, 5.0], [10.0 + offset, 5.0, 5.0], [20.0 + offset, 8.0, 5.0]]
    return results


def test_trajectory_figure_from_the_episodes_field(tmp_path):
    run = tmp_path / "run"
    write_eval(run, "init", with_trajectories(episodes(lambda s, i, seed: i == 0), 0.0))
    write_eval(run, "final", with_trajectories(episodes(lambda s, i, seed: i < 2), 3.0))
    write_stage(run, "stage1", [0.1, 0.3], {"collision": 1})
    paths = report("all", [run], tmp_path / "out", formats=["md"])
    fig = tmp_path / "out" / "figures" / "trajectories.png"
    assert fig in paths and fig.read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "out" / "figures" / "learning_curves.png").is_file()
    cases = trajectory_cases(with_trajectories(episodes(lambda s, i, seed: i == 0), 0.0),
                             with_trajectories(episodes(lambda s, i, seed: i < 2), 3.0), {})
    # tasks the final policy solved and the initial one did not come first, one per split
    assert [c["title"].split()[1] for c in cases[:3]] == [f"{s}-1" for s in SPLIT_FILES]
    assert cases[0]["outcomes"] == ("collision", "success")
    titles = [c["title"].split()[1] for c in cases]
    assert len(cases) == 4 and len(set(titles)) == 4  # distinct tasks, not the same task under another seed
