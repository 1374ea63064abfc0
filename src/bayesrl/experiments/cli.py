"""The ``bayesrl`` command line: list, show, run, reproduce, summarise, report, claims, demo.

Exit codes: 0 on success; 2 on bad input (unknown experiment, algorithm, figure or key, a
value of the wrong type or out of range, an algorithm that does not apply to the env, a
memory estimate over the budget, an ``--out`` that is not a directory we may write, holds
another config's results or is locked by another run, a damaged results file, any OS
error), with one line on stderr naming what is wrong and what is allowed, and nothing
written; 1 when some cells failed while computing (each named; the others are kept).
Files of a results directory that are not counted are reported as ``bayesrl: warning:``
lines.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from bayesrl.envs import ENVIRONMENTS, make_core
from bayesrl.errors import CellsFailed, ConfigError, DamagedFileError, ResultsWarning
from bayesrl.experiments import registry
from bayesrl.experiments.base import apply_settings, config_from_dict, config_keys
from bayesrl.experiments.runner import BACKENDS, RunReport, rebuild_outputs, run_experiment
from bayesrl.experiments.store import ResultsStore
from bayesrl.utils import parse_bytes

#: Shorter episode caps for the demo's controller table where the thesis's are long.
DEMO_MAX_STEPS = {"bayesrl/Bicycle-v0": 5000}


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit code 2."""


def _parse_settings(pairs: Sequence[str]) -> dict[str, str]:
    settings: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"--set expects key=value, got {pair!r}")
        settings[key.strip()] = value.strip()
    return settings


def _csv(text: str | None) -> list[str] | None:
    """``--algorithms``: None when not given; a given list must name at least one."""
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise UsageError(f"--algorithms names no algorithm: {text!r}; omit it for the default set")
    return names


# -- commands ---------------------------------------------------------------------------
def cmd_list(args: argparse.Namespace) -> int:
    print("experiments:")
    for name, exp in registry.experiments().items():
        print(f"  {name:<16} {exp.title}")
        for alg, doc in exp.algorithms.items():
            print(f"      {alg:<14} {doc}")
    print("environments:")
    for env_id, (env_cls, _) in ENVIRONMENTS.items():
        first = next(
            line.strip()
            for line in (env_cls.__doc__ or "").splitlines()
            if line.strip() and not line.strip().startswith("#")
        )
        print(f"  {env_id:<24} {first[:70]}")
    print("figures (bayesrl reproduce FIGURE):")
    figures = registry.figures()
    for fig_id in sorted({*figures, *registry.PLANNED_FIGURES}, key=_figure_order):
        if fig_id in figures:
            print(f"  {fig_id:<8} {figures[fig_id].title}")
        else:
            print(f"  {fig_id:<8} not yet: {registry.PLANNED_FIGURES[fig_id]}")
    return 0


def _figure_order(fig_id: str) -> tuple[int, int]:
    chapter, number = fig_id.removeprefix("fig").split(".")
    return int(chapter), int(number)


def cmd_show(args: argparse.Namespace) -> int:
    experiment = registry.get_experiment(args.experiment)
    print(f"{experiment.name}: {experiment.title}")
    print(f"value: {experiment.value_definition}")
    print(f"algorithms: {', '.join(experiment.algorithms)}")
    keys = config_keys(experiment.config_cls)
    width = max(len(k.name) for k in keys)
    print(f"\n{'key':<{width}}  {'type':<44}  {'default':<10}  meaning")
    for key in keys:
        default = repr(key.default) if isinstance(key.default, str) else str(key.default)
        print(f"{key.name:<{width}}  {key.type_name:<44}  {default:<10}  {key.doc}")
    return 0


def _print_report(report: RunReport) -> None:
    summary = report.summary
    print(
        f"\n{summary['experiment']}: {report.ran} cells run, {report.skipped} skipped "
        f"-> {report.out}"
    )
    print(_results_table(summary))


def _results_table(summary: dict[str, Any]) -> str:
    """The run's table; the "solved" columns only for experiments with a solved return
    (a ``threshold`` in the headline), where they have a meaning."""
    headline = summary.get("headline", {})
    solved_columns = "threshold" in headline
    width = max([15, *(len(alg) for alg in summary["algorithms"])]) + 1
    header = (
        f"{'algorithm':<{width}}{'runs':>5}{'final mean':>13}{'final IQM':>12}{'95% interval':>22}"
    )
    lines = [header + (f"{'solved at (median)':>21}{'solved runs':>13}" if solved_columns else "")]
    for alg, stats in summary["algorithms"].items():
        last = stats["curve"][-1]
        interval = f"[{last['ci95_low']:.1f}, {last['ci95_high']:.1f}]"
        iqm = last.get("iqm")
        line = (
            f"{alg:<{width}}{len(stats['runs']):>5}{last['mean']:>13.1f}"
            f"{('' if iqm is None else format(iqm, '.1f')):>12}{interval:>22}"
        )
        if solved_columns:
            h = headline.get(alg, {})
            solved = h.get("median_episodes_to_threshold")
            frac = h.get("fraction_reaching_threshold")
            line += (
                f"{('never' if solved is None else format(solved, '.0f')):>21}"
                f"{('' if frac is None else format(frac, '.0%')):>13}"
            )
        lines.append(line)
    lines.append("(interval: the IQM's stratified-bootstrap 95% interval across runs)")
    if solved_columns:
        lines.append(f"(solved = value >= {headline['threshold']}; x = {summary['x_label']})")
    return "\n".join(lines)


def _run(
    experiment_name: str,
    algorithms: list[str] | None,
    runs: int,
    seed: int,
    settings: dict[str, Any],
    out: Path,
    args: argparse.Namespace,
) -> RunReport:
    experiment = registry.get_experiment(experiment_name)
    config = apply_settings(experiment.default_config(), settings)
    chosen = experiment.check_algorithms(
        experiment.default_algorithms(config) if algorithms is None else algorithms, config
    )
    return run_experiment(
        experiment,
        config,
        chosen,
        runs=runs,
        seed=seed,
        out=out,
        backend=args.backend,
        workers=args.workers,
        address=args.address,
        quiet=args.quiet,
        memory=_memory_budget(args.memory_budget),
        log=lambda message: print(message, file=sys.stderr),
    )


def _memory_budget(text: str | None) -> int | None:
    if text is None:
        return None
    try:
        return parse_bytes("--memory-budget", text)
    except ValueError as err:
        raise UsageError(str(err)) from None


def cmd_run(args: argparse.Namespace) -> int:
    out = Path(args.out or f"bayesrl-results/{args.experiment}")
    report = _run(
        args.experiment,
        _csv(args.algorithms),
        args.runs,
        args.seed,
        _parse_settings(args.set),
        out,
        args,
    )
    _print_report(report)
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    figure = registry.get_figure(args.figure)
    settings = dict(figure.settings)
    if args.quick:
        settings.update(figure.quick_settings)
    if args.runs is None:
        runs = figure.quick_runs if args.quick else figure.runs
    else:
        runs = args.runs
    out = Path(args.out or f"bayesrl-results/{figure.id}{'-quick' if args.quick else ''}")
    print(f"{figure.id}: {figure.title}" + (" [--quick]" if args.quick else ""))
    report = _run(figure.experiment, list(figure.algorithms), runs, args.seed, settings, out, args)
    _print_report(report)
    return 0


def cmd_summarise(args: argparse.Namespace) -> int:
    """Rebuild curves.csv, summary.json and curves.png from the cells a results directory
    holds, e.g. of a run that was interrupted or is still going, and print the table."""
    store = ResultsStore(Path(args.dir))
    manifest = store.manifest()
    experiment = registry.get_experiment(manifest["experiment"])
    try:
        config = config_from_dict(experiment.config_cls, manifest["config"])
    except (TypeError, ValueError, AttributeError) as err:
        raise DamagedFileError(
            f"{store.root / 'manifest.json'} holds a config that cannot be read: {err}"
        ) from None
    cells = store.cells()
    if not cells:
        raise ConfigError(f"{args.dir} holds no finished cells yet")
    summary = rebuild_outputs(experiment, config, store, cells)
    print(f"{summary['experiment']}: {len(cells)} cells in {args.dir}")
    print(_results_table(summary))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from bayesrl.reports.html import write_report

    path = write_report(Path(args.dir))
    print(f"wrote {path}")
    return 0


def cmd_claims(args: argparse.Namespace) -> int:
    """Evaluate every thesis claim on the results in DIR ... (default: the repository's
    results/); print the table, or write it as Markdown with --markdown PATH. With
    --tracked, only the files git tracks count, as staged: how docs/reproduction.md is made
    while figure runs write new cells beside the committed ones."""
    import tempfile

    from bayesrl.experiments.claims import (
        default_results_dir,
        evaluate_all,
        render_markdown,
        render_text,
        tracked_copy,
    )

    dirs = [Path(d) for d in args.dirs] or [default_results_dir()]
    with tempfile.TemporaryDirectory(prefix="bayesrl-claims-") as tmp:
        if args.tracked:
            dirs = [tracked_copy(d, Path(tmp) / str(i)) for i, d in enumerate(dirs)]
        results, improvements = evaluate_all(dirs)
    if args.markdown:
        flags = " --tracked" if args.tracked else ""
        listed = f" {' '.join(args.dirs)}" if args.dirs else ""
        command = f"bayesrl claims{listed}{flags} --markdown {args.markdown}"
        Path(args.markdown).write_text(render_markdown(results, command, improvements))
        print(f"wrote {args.markdown}")
    else:
        print(render_text(results, improvements))
    return 0


def controller_table(episodes: int, seed: int) -> str:
    """Mean ± sd return of each control domain's reference controller and of random policies.

    The control domains are the policy-search ones (chapters 5 and 6); the coloured maze of
    chapter 3 has no parametric policy class to draw random policies from.
    """
    from bayesrl.envs.rollout import rollout, run_controller
    from bayesrl.experiments.policy_search import ENV_SPECS
    from bayesrl.models.policy import policy_for

    lines = [f"{'environment':<24}{'d':>5}{'reference return':>22}{'random-policy return':>24}"]
    env_ids = [env_id for env_id, _ in ENV_SPECS.values()]
    seeds = np.random.SeedSequence(seed).spawn(len(env_ids))
    for env_id, seq in zip(env_ids, seeds, strict=True):
        kwargs = {"max_steps": DEMO_MAX_STEPS[env_id]} if env_id in DEMO_MAX_STEPS else {}
        core = make_core(env_id, **kwargs)
        rng = np.random.default_rng(seq)
        r_ref = run_controller(core, core.reference_controller(), episodes, rng).returns()
        policy = policy_for(core)
        thetas = rng.uniform(-1.0, 1.0, size=(episodes, policy.dim))
        r_rand = rollout(core, policy, thetas, 1, rng).returns()
        lines.append(
            f"{env_id:<24}{policy.dim:>5}"
            f"{r_ref.mean():>13.1f} ± {r_ref.std():<6.1f}"
            f"{r_rand.mean():>15.1f} ± {r_rand.std():<6.1f}"
        )
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    from bayesrl.experiments.demo import run_demo

    run_demo(args)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bayesrl", description="Bayesian RL with transfer (Wilson 2012): experiments."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="experiments, environments and reproducible figures")
    p_show = sub.add_parser("show", help="an experiment's keys with types, defaults, meaning")
    p_show.add_argument("experiment")

    def backend_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
        p.add_argument("--out", help="results directory")
        p.add_argument("--backend", default="local", help=f"one of {', '.join(BACKENDS)}")
        p.add_argument("--workers", type=int, default=1, help="parallel cells (default 1)")
        p.add_argument("--address", help="Ray cluster address (with --backend ray)")
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        p.add_argument(
            "--memory-budget",
            metavar="SIZE",
            help="bytes one cell may allocate, e.g. 8G (default: BAYESRL_MEMORY_BUDGET or "
            "half the machine's memory)",
        )

    p_run = sub.add_parser("run", help="run an experiment's cells (resumes in --out)")
    p_run.add_argument("experiment")
    p_run.add_argument("--algorithms", help="comma-separated; default all")
    p_run.add_argument("--runs", type=int, default=1, help="runs per algorithm (default 1)")
    p_run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config key")
    backend_options(p_run)

    p_rep = sub.add_parser("reproduce", help="a thesis figure at the thesis's settings")
    p_rep.add_argument("figure")
    p_rep.add_argument("--quick", action="store_true", help="small version, minutes on 2 cores")
    p_rep.add_argument("--runs", type=int, help="override the number of runs")
    backend_options(p_rep)

    p_sum = sub.add_parser(
        "summarise", help="rebuild DIR's summary.json, curves.csv and plot from its cells"
    )
    p_sum.add_argument("dir")

    p_report = sub.add_parser("report", help="write DIR/report.html")
    p_report.add_argument("dir")

    p_claims = sub.add_parser(
        "claims", help="every thesis claim, evaluated on the results found, with a verdict"
    )
    p_claims.add_argument("dirs", nargs="*", metavar="DIR", help="default: the repo's results/")
    p_claims.add_argument("--markdown", metavar="PATH", help="write the table as Markdown")
    p_claims.add_argument(
        "--tracked",
        action="store_true",
        help="read only the results files git tracks, as staged (not cells a run is writing)",
    )

    p_demo = sub.add_parser("demo", help="a small run of every experiment family, with reports")
    backend_options(p_demo)
    p_demo.set_defaults(out="bayesrl-demo")
    return parser


COMMANDS = {
    "list": cmd_list,
    "show": cmd_show,
    "run": cmd_run,
    "reproduce": cmd_reproduce,
    "summarise": cmd_summarise,
    "report": cmd_report,
    "claims": cmd_claims,
    "demo": cmd_demo,
}


@contextmanager
def _warnings_as_lines() -> Iterator[None]:
    """Results warnings as one ``bayesrl: warning:`` line each on stderr."""

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: Any = None,
        line: str | None = None,
    ) -> None:
        if issubclass(category, ResultsWarning):
            print(f"bayesrl: warning: {message}", file=sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        previous = warnings.showwarning
        warnings.showwarning = show
        warnings.simplefilter("always", ResultsWarning)
        yield


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with _warnings_as_lines():
            return COMMANDS[args.command](args)
    except (ConfigError, UsageError) as err:
        print(f"bayesrl: error: {_one_line(str(err))}", file=sys.stderr)
        return 2
    except OSError as err:  # a path we cannot create, read or write
        where = f": {err.filename}" if err.filename else ""
        print(f"bayesrl: error: {err.strerror or err}{where}", file=sys.stderr)
        return 2
    except CellsFailed as err:
        print(f"bayesrl: error: {_one_line(str(err))}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
