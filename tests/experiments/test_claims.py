"""Claims as code: declarations, verdicts on synthetic results, the CLI, docs/reproduction.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import CellResult, config_to_dict
from bayesrl.experiments.claims import (
    Check,
    Improvement,
    Measure,
    NotBelowAtEveryX,
    claim_specs,
    default_results_dir,
    evaluate_claims,
    evaluate_improvements,
    find_results,
    first_solved,
    improvement_specs,
    pick,
    render_markdown,
    tracked_copy,
)
from bayesrl.experiments.cli import main
from bayesrl.experiments.registry import get_experiment, get_figure
from bayesrl.experiments.store import ResultsStore, StoredCell

REPO = Path(__file__).resolve().parents[2]


def _measures(check: object) -> list[Measure]:
    if isinstance(check, Check):
        return [m for m in (check.left, check.right) if isinstance(m, Measure)]
    return []


def test_every_claim_rests_on_declared_sources_and_their_algorithms() -> None:
    claims, specs = claim_specs()
    ids = [c.id for c in claims]
    assert len(ids) == len(set(ids))
    assert {i[0] for i in ids} == {"3", "4", "5", "6"}
    for claim in claims:
        assert claim.thesis and claim.section.startswith("sec. ") and claim.checks
        for check in claim.checks:
            for measure in _measures(check):
                spec = specs[measure.source]
                assert measure.algorithm in spec.algorithms, (claim.id, measure.algorithm)
            if isinstance(check, NotBelowAtEveryX):
                spec = specs[check.source]
                assert {check.left, check.right} <= set(spec.algorithms)


def _write_fig56(root: Path, solved: dict[str, list[float | None]], **settings: object) -> Path:
    """A results directory named fig5.6 holding ``episodes_to_threshold`` per run."""
    figure = get_figure("fig5.6")
    experiment = get_experiment("policy-search")
    from bayesrl.experiments.base import apply_settings

    config = apply_settings(experiment.default_config(), {**figure.settings, **settings})
    out = root / "fig5.6"
    store = ResultsStore(out)
    store.write_manifest(
        {"experiment": "policy-search", "seed": 0, "config": config_to_dict(config)}
    )
    for algorithm, values in solved.items():
        for run, value in enumerate(values):
            rows = [(10.0, 0.0), (1500.0, 1000.0)]
            store.write_cell(
                algorithm, run, CellResult(rows, {"episodes_to_threshold": value}), 1.0
            )
    return out


def _claim(results: list, claim_id: str):  # type: ignore[no-untyped-def]
    return next(r for r in results if r.claim.id == claim_id)


def test_verdicts_follow_the_numbers_and_the_scale(tmp_path: Path) -> None:
    runs = get_figure("fig5.6").runs
    good = {
        "mboa": [20.0] * runs,
        "boa-bbk": [30.0] * (runs - 1) + [None],  # median 30: holds
        "q-cmac": [None] * runs,  # never: >= 1250 holds
        "olpomdp": [1300.0] * runs,
    }
    _write_fig56(tmp_path / "a", good)
    assert _claim(evaluate_claims([tmp_path / "a"]), "5g").verdict == "reproduced"

    _write_fig56(tmp_path / "b", {k: v[:2] for k, v in good.items()})  # 2 runs: below scale
    result = _claim(evaluate_claims([tmp_path / "b"]), "5g")
    assert result.verdict == "partial"
    assert any("2 runs (thesis 20)" in g for s in result.sources for g in s.gaps)

    slow = {**good, "mboa": [200.0] * runs}
    _write_fig56(tmp_path / "c", slow)
    result = _claim(evaluate_claims([tmp_path / "c"]), "5g")
    assert result.verdict == "partial"
    assert [p.holds for p in result.parts] == [False, True, True, True]
    assert "200 [200, 200] (20 runs)" in result.parts[0].ours

    fail = {"mboa": [500.0] * runs, "boa-bbk": [None] * runs, "q-cmac": [50.0] * runs}
    _write_fig56(tmp_path / "d", fail)
    assert _claim(evaluate_claims([tmp_path / "d"]), "5g").verdict == "not reproduced"
    assert _claim(evaluate_claims([tmp_path / "d"]), "5a").verdict == "not run"


def test_cells_begun_and_saved_in_partial_are_named_not_counted(tmp_path: Path) -> None:
    out = _write_fig56(tmp_path, {"mboa": [20.0, 30.0]})
    store = ResultsStore(out)
    for algorithm, run in (("mboa", 2), ("mboa", 0), ("dyna-q", 0)):  # run 0: stored already
        store.partial_path(algorithm, run).parent.mkdir(exist_ok=True)
        store.partial_path(algorithm, run).write_bytes(b"saved")
    (found,) = find_results([tmp_path])
    assert found.in_progress == (("dyna-q", 0), ("mboa", 2))
    source = _claim(evaluate_claims([tmp_path]), "5g").sources[0]
    assert source.in_progress == (("mboa", 2),)  # dyna-q is not among fig5.6's algorithms
    assert source.text().endswith("; begun, not counted: mboa run 2")
    assert "2 runs (thesis 20)" in source.text()
    # The two stored mboa cells took 1 s each (_write_fig56): what the results cost.
    assert (source.cells, source.cell_seconds) == (2, 2.0)
    assert "; 2 cells, 2 s of cell wall time;" in source.text()


def test_a_sources_cost_is_told_in_the_unit_a_reader_takes_in() -> None:
    from bayesrl.experiments.claims import _duration

    assert [_duration(s) for s in (45.4, 89.0, 90.0, 720.0, 5399.0, 5400.0, 12240.0)] == [
        "45 s",
        "89 s",
        "2 min",
        "12 min",
        "90 min",
        "1.5 h",
        "3.4 h",
    ]


def test_the_source_at_scale_is_preferred(tmp_path: Path) -> None:
    runs = get_figure("fig5.6").runs
    _write_fig56(tmp_path / "small", {"mboa": [1.0, 2.0]})
    (tmp_path / "small" / "fig5.6").rename(tmp_path / "fig5.6-quick")
    _write_fig56(tmp_path, {"mboa": [1.0] * runs})
    found = find_results([tmp_path])
    assert sorted(r.name for r in found) == ["fig5.6", "fig5.6-quick"]
    assert pick(get_figure("fig5.6"), found).name == "fig5.6"  # type: ignore[union-attr]
    # Settings off the figure's count as below scale, whatever the runs.
    _write_fig56(tmp_path / "e", {"mboa": [1.0] * runs}, episodes=300)
    gaps = _claim(evaluate_claims([tmp_path / "e"]), "5g").sources[0].gaps
    assert gaps == ("episodes=300 (figure 1500)",)


def test_the_figures_settings_beat_more_runs_of_other_settings(tmp_path: Path) -> None:
    """Both below the figure's runs: 4 runs at other settings (a figure whose setting
    changed, its old directory renamed) lose to 2 runs at the figure's."""
    _write_fig56(tmp_path / "old", {"mboa": [1.0] * 4}, episodes=300)
    (tmp_path / "old" / "fig5.6").rename(tmp_path / "fig5.6-short")
    _write_fig56(tmp_path, {"mboa": [1.0] * 2})
    found = find_results([tmp_path])
    assert pick(get_figure("fig5.6"), found).name == "fig5.6"  # type: ignore[union-attr]
    (tmp_path / "fig5.6").rename(tmp_path / "fig5.6-two")  # ties on settings: more cells win
    _write_fig56(tmp_path / "new", {"mboa": [1.0] * 3})
    (tmp_path / "new" / "fig5.6").rename(tmp_path / "fig5.6-three")
    found = find_results([tmp_path])
    assert pick(get_figure("fig5.6"), found).name == "fig5.6-three"  # type: ignore[union-attr]


def test_results_under_a_superseded_default_are_named_and_ranked_below(tmp_path: Path) -> None:
    """A directory computed before boa-bbk's default became the pooled kernel: at the
    figure's settings and runs, yet not the figure as it runs today; the gap names the key,
    the claim is partial, and a smaller directory under today's defaults is preferred. A
    key added since the directory was written (absent from its manifest) counts at the value
    that reproduces the old code."""
    runs = get_figure("fig5.6").runs
    solved = {"mboa": [20.0] * runs, "boa-bbk": [30.0] * runs, "q-cmac": [None] * runs}
    solved["olpomdp"] = [1300.0] * runs
    old = _write_fig56(tmp_path / "old", solved, **{"bo.bbk_states": "own"})
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["config"]["bo"]["bbk_max_states"]  # written before the key existed
    (old / "manifest.json").write_text(json.dumps(manifest))
    result = _claim(evaluate_claims([tmp_path / "old"]), "5g")
    assert result.sources[0].gaps == ("bo.bbk_states='own' (now 'pooled')",)
    assert result.verdict == "partial"
    old.rename(tmp_path / "fig5.6-own-bbk")
    # A run under today's defaults that has only written its manifest is not preferred: the
    # claim keeps resting on the results there are.
    _write_fig56(tmp_path, {})
    found = find_results([tmp_path])
    assert pick(get_figure("fig5.6"), found).name == "fig5.6-own-bbk"  # type: ignore[union-attr]
    assert _claim(evaluate_claims([tmp_path]), "5g").verdict == "partial"
    _write_fig56(tmp_path, {"mboa": [1.0, 2.0]})
    found = find_results([tmp_path])
    assert pick(get_figure("fig5.6"), found).name == "fig5.6"  # type: ignore[union-attr]


def test_no_negative_transfer_fails_at_one_bad_point(tmp_path: Path) -> None:
    check = NotBelowAtEveryX("fig3.4", "hb-mtrl", "uninformed")
    from bayesrl.experiments.store import StoredCell

    def cells(values: list[list[float]]) -> list[StoredCell]:
        return [
            StoredCell("a", r, [(float(x + 1), v) for x, v in enumerate(row)], {}, 0.0, [])
            for r, row in enumerate(values)
        ]

    ok = {"hb-mtrl": cells([[5, 6, 7]] * 3), "uninformed": cells([[5, 5, 5]] * 3)}
    assert check.evaluate({"fig3.4": ok}).holds is True
    bad = {"hb-mtrl": cells([[5, 4, 7]] * 3), "uninformed": cells([[5, 5, 5]] * 3)}
    part = check.evaluate({"fig3.4": bad})
    assert part.holds is False and "x=2" in part.ours


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["claims", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing is not a directory" in err[0]
    assert main(["claims", str(tmp_path)]) == 2
    assert "holds no results directory" in capsys.readouterr().err
    _write_fig56(tmp_path, {"mboa": [500.0, 600.0]})
    assert main(["claims", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "5g    | not reproduced" in out or "5g    | partial" in out
    counts = next(line for line in out.splitlines() if " claims: " in line)
    assert counts.startswith(f"{len(claim_specs()[0])} claims: ")
    # The improvements come after the counts, which are the thesis's method's alone.
    assert out.index(counts) < out.index("Beyond the thesis's method")


def test_docs_reproduction_md_is_current(tmp_path: Path) -> None:
    """Regenerate with `bayesrl claims --tracked --markdown docs/reproduction.md`: the
    results as git tracks them, so that a figure run writing cells does not fail this."""
    assert default_results_dir() == REPO / "results"
    if (REPO / ".git").exists():
        results = tracked_copy(default_results_dir(), tmp_path)
    else:  # an unpacked source tree: every file there is the committed one
        results = default_results_dir()
    expected = render_markdown(
        evaluate_claims([results]),
        "bayesrl claims --tracked --markdown docs/reproduction.md",
        evaluate_improvements([results]),
    )
    assert (REPO / "docs" / "reproduction.md").read_text() == expected


def test_tracked_copy_leaves_out_what_git_does_not_track(tmp_path: Path) -> None:
    import subprocess

    repo = tmp_path / "repo"
    cells = repo / "results" / "fig" / "cells"
    cells.mkdir(parents=True)
    (cells / "a__run000.json").write_text("{}")
    (repo / "results" / "fig" / "manifest.json").write_text('{"experiment": "x"}')
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "results"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "x"], check=True)
    (cells / "a__run001.json").write_text("{}")  # a run writing: untracked
    (cells / "a__run000.json").write_text('{"changed": 1}')  # not staged
    (cells / "a__run002.json").write_text("{}")
    subprocess.run([*git, "add", str(cells / "a__run002.json")], check=True)  # staged
    copy = tracked_copy(repo / "results", tmp_path / "copy")
    assert copy == tmp_path / "copy" / "results"
    assert sorted(p.name for p in (copy / "fig" / "cells").iterdir()) == [
        "a__run000.json",
        "a__run002.json",
    ]
    assert (copy / "fig" / "cells" / "a__run000.json").read_text() == "{}"
    outside = tmp_path / "plain"
    outside.mkdir()
    with pytest.raises(ConfigError, match=r"--tracked needs .* inside a git work tree"):
        tracked_copy(outside, tmp_path / "copy2")


def test_committed_results_are_read(tmp_path: Path) -> None:
    result = _claim(evaluate_claims([default_results_dir()]), "4a")
    directory = result.sources[0].directory
    assert directory is not None
    assert directory == "claim4a-map1" or directory.startswith("claim4a-map1-")
    cells = (REPO / "results" / directory / "cells").glob("bps__run*.json")
    wins = [json.loads(p.read_text())["metrics"]["win_rate"] for p in cells]
    assert len(wins) >= 2
    assert result.parts[0].ours.endswith(f"({len(wins)} runs)")
    # The IQM lies between the runs' extremes, so their side of 0.95 decides the part.
    if min(wins) >= 0.95 or max(wins) < 0.95:
        assert result.parts[0].holds is (min(wins) >= 0.95)


def test_first_solved_is_censored_and_undefined_where_not_recorded() -> None:
    """Claim 5b's measure: None (never solved) counts as never, a cell without the metric
    (made before it existed) is left out rather than read as never."""
    measure = first_solved("fig5.4", "mboa-hand")

    def cell(metrics: dict[str, object]) -> StoredCell:
        return StoredCell("mboa-hand", 0, [(10.0, -150.0)], metrics, 1.0, [])

    assert measure.per_run(cell({"first_solved_episode": 4})) == 4.0
    assert measure.per_run(cell({"first_solved_episode": None})) >= 1e15  # type: ignore[operator]
    assert measure.per_run(cell({"episodes_to_threshold": 10.0})) is None
    assert measure.statistic == "median"
    claims, _ = claim_specs()
    five_b = next(c for c in claims if c.id == "5b")
    assert five_b.checks[0].left.label == measure.label  # type: ignore[union-attr]


def test_improvements_rest_only_on_results_at_the_changed_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An improvement's claim reads the directory at the figure's settings with the change
    over them (fig5.6-<suffix>), never the figure's own; the claims table keeps reading the
    figure's own."""
    import bayesrl.experiments.claims as claims_module

    change = Improvement(settings={"bo.rho": 2.0}, claims=("5g",), why="a wider kernel")
    monkeypatch.setattr(claims_module, "improvement_specs", lambda: [change])
    runs = get_figure("fig5.6").runs
    thesis = {"mboa": [500.0] * runs, "boa-bbk": [None] * runs, "q-cmac": [50.0] * runs}
    _write_fig56(tmp_path, thesis)
    (imp,) = evaluate_improvements([tmp_path])
    (result,) = imp.results
    assert result.verdict == "not run"
    assert result.sources[0].directory is None
    assert "--set bo.rho=2.0 --out results/fig5.6-2.0" in result.sources[0].command

    better = {
        "mboa": [20.0] * runs,
        "boa-bbk": [30.0] * runs,
        "q-cmac": [None] * runs,
        "olpomdp": [1300.0] * runs,
    }
    _write_fig56(tmp_path / "changed", better, **{"bo.rho": 2.0})
    (tmp_path / "changed" / "fig5.6").rename(tmp_path / "fig5.6-2.0")
    (imp,) = evaluate_improvements([tmp_path])
    assert imp.results[0].verdict == "reproduced"
    assert imp.results[0].sources[0].directory == "fig5.6-2.0"
    assert _claim(evaluate_claims([tmp_path]), "5g").verdict == "not reproduced"
    text = claims_module.render_text(evaluate_claims([tmp_path]), [imp])
    assert "bo.rho=2.0: a wider kernel" in text
    markdown = render_markdown(evaluate_claims([tmp_path]), "cmd", [imp])
    assert "| `bo.rho=2.0` | 5g |" in markdown and "**`bo.rho=2.0`** — a wider kernel." in markdown
    assert markdown.count("## Beyond the thesis's method") == 1


def test_an_improvement_affecting_some_algorithms_reads_the_rest_from_the_figure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With ``affects``, the changed directory need hold only the algorithms the change can
    alter; the others' cells are the figure's own, and each source part is shown apart."""
    import bayesrl.experiments.claims as claims_module

    runs = get_figure("fig5.6").runs
    thesis = {
        "mboa": [500.0] * runs,
        "boa-bbk": [30.0] * runs,
        "q-cmac": [None] * runs,
        "olpomdp": [1300.0] * runs,
    }
    _write_fig56(tmp_path, thesis)
    _write_fig56(tmp_path / "changed", {"mboa": [20.0] * runs}, **{"bo.rho": 2.0})
    (tmp_path / "changed" / "fig5.6").rename(tmp_path / "fig5.6-2.0")
    (tmp_path / "changed").rmdir()
    everything = Improvement(settings={"bo.rho": 2.0}, claims=("5g",), why="a wider kernel")
    monkeypatch.setattr(claims_module, "improvement_specs", lambda: [everything])
    (imp,) = evaluate_improvements([tmp_path])
    assert imp.results[0].verdict == "partial"  # boa-bbk, q-cmac, olpomdp: not in fig5.6-2.0
    mboa_only = Improvement(
        settings={"bo.rho": 2.0}, claims=("5g",), why="a wider kernel", affects=("mboa",)
    )
    monkeypatch.setattr(claims_module, "improvement_specs", lambda: [mboa_only])
    (imp,) = evaluate_improvements([tmp_path])
    (result,) = imp.results
    assert result.verdict == "reproduced"
    changed, kept = result.sources
    assert (changed.id, changed.directory) == ("fig5.6 (mboa)", "fig5.6-2.0")
    assert (kept.id, kept.directory) == ("fig5.6 (all but mboa)", "fig5.6")
    assert changed.cells == runs and kept.cells == 3 * runs
    assert "--algorithms mboa --runs 20" in changed.command and "bo.rho=2.0" in changed.command
    thesis_5g = _claim(evaluate_claims([tmp_path]), "5g")  # the figure's own mboa: 500
    assert [p.holds for p in thesis_5g.parts] == [False, True, True, True]
    (tmp_path / "fig5.6-2.0").rename(tmp_path / "elsewhere")
    (imp,) = evaluate_improvements([tmp_path / "fig5.6"])
    # boa-bbk, q-cmac and olpomdp hold in the figure's own results, but they say nothing
    # of the change: with no mboa at the changed settings, the change is not run.
    assert imp.results[0].verdict == "not run"
    assert [p.holds for p in imp.results[0].parts] == [None, True, True, True]
    assert imp.results[0].sources[0].directory is None


def test_declared_improvements_change_their_figures_and_name_known_claims(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from bayesrl.experiments.base import apply_settings

    claims, specs = claim_specs()
    by_id = {c.id: c for c in claims}
    improvements = improvement_specs()
    assert improvements
    for imp in improvements:
        for claim_id in imp.claims:
            for source in by_id[claim_id].sources:
                spec = specs[source]
                assert any(spec.settings.get(k) != v for k, v in imp.settings.items())
                experiment = get_experiment(spec.experiment)
                apply_settings(experiment.default_config(), {**spec.settings, **imp.settings})
    import bayesrl.experiments.mtrl as mtrl

    bad = Improvement(settings={"class_params": "posterior"}, claims=("3z",), why="x")
    monkeypatch.setattr(mtrl, "IMPROVEMENTS", (bad,))
    with pytest.raises(ConfigError, match="unknown claims \\['3z'\\]"):
        improvement_specs()
    stray = Improvement(
        settings={"class_params": "posterior"}, claims=("3d",), why="x", affects=("mboa",)
    )
    monkeypatch.setattr(mtrl, "IMPROVEMENTS", (stray,))
    with pytest.raises(ConfigError, match="affects \\['mboa'\\], which none of its claims"):
        improvement_specs()
