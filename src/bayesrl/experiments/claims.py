"""The thesis's claims as code, evaluated on the results found (``bayesrl claims``).

Each experiment module declares, beside its ``FIGURES``, the claims of its chapter as
``CLAIMS`` (a tuple of :class:`Claim`) and, where a claim rests on a run that is no figure of
the thesis (e.g. learning from expert battles alone, claim 4a), that run as ``CLAIM_RUNS``
(:class:`~bayesrl.experiments.base.Figure` records that ``bayesrl reproduce`` does not list).

A claim is an id (``3a``), the thesis's sentence and section, the metric, and a predicate
made of :class:`Check` parts; each part compares a :class:`Measure` — one number per run
(the final value, the value at x, a per-run metric, episodes until solved, …) summarised
across runs by its IQM (or median) with a stratified-bootstrap 95% interval
(:mod:`bayesrl.reports.statistics`) — with a number or with another measure.

Results are found by directory name: a claim resting on ``fig5.6`` uses ``DIR/fig5.6`` or
``DIR/fig5.6-<anything>`` (e.g. ``fig4.5-scaled``) whose manifest is of the figure's
experiment; the one at the figure's scale is preferred, then one computed under the
figure's config of today, then the one with most runs. A source below the figure's scale
(its settings or run count differ from the thesis's), or computed under a default that has
changed since (``bo.bbk_states='own' (now 'pooled')``), is named with the gaps.

Changes of ours past the thesis's method are declared as ``IMPROVEMENTS`` (a tuple of
:class:`Improvement`: config keys and the claims that judge them). ``bayesrl claims`` shows
them apart, after the table: each claim evaluated again on the results at its figures'
settings with the change's keys over them (``fig3.5-posterior`` for
``class_params=posterior``), so the table's verdicts and counts remain the thesis's method's.
A change that alters only some algorithms names them (``affects``); the rest are read from
the figure's own results. A change with no results at its settings is *not run*, whatever
the figure's own results say.

Verdicts: *reproduced* (every part holds, every source at the stated scale), *partial*
(every part holds below the stated scale, or only some parts hold), *not reproduced* (no
part holds), *not run* (no results for any part).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import pkgutil
import subprocess
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bayesrl.errors import ConfigError
from bayesrl.experiments.base import Figure
from bayesrl.experiments.store import (
    MANIFEST,
    ResultsStore,
    StoredCell,
    group_by_algorithm,
    with_added_keys,
)
from bayesrl.reports.statistics import iqm, stratified_bootstrap_interval

Verdict = Literal["reproduced", "partial", "not reproduced", "not run"]
Relation = Literal[">=", "<=", "better", "worse", "comparable", "not below"]

#: Stands for "never" (a threshold not reached within the budget) in episode counts.
NEVER = 1e15

# ----------------------------------------------------------------------------- measures


@dataclass(frozen=True)
class Measure:
    """One number per run of ``algorithm`` in the results of ``source``.

    Attributes:
        source: the figure id (``fig5.6``) or claim run (``claim4a-map1``) it is read from.
        algorithm: the algorithm whose runs are summarised.
        label: what the number is, for the table (``final value``, ``episodes to solved``).
        per_run: the number of one stored run, None where the run does not define it.
        statistic: across runs, ``"iqm"`` or ``"median"`` (censored counts).
    """

    source: str
    algorithm: str
    label: str
    per_run: Callable[[StoredCell], float | None]
    statistic: Literal["iqm", "median"] = "iqm"


def final(source: str, algorithm: str) -> Measure:
    """The last curve value of each run."""
    return Measure(source, algorithm, "final value", lambda c: c.rows[-1][1] if c.rows else None)


def at(source: str, algorithm: str, x: float) -> Measure:
    """Each run's curve value at the last point with x′ ≤ ``x``."""

    def value(cell: StoredCell) -> float | None:
        points = [v for px, v in cell.rows if px <= x]
        return points[-1] if points else None

    return Measure(source, algorithm, f"value at x={x:g}", value)


def cost_at(source: str, algorithm: str, x: float) -> Measure:
    """Each run's cost (minus the curve value) at the last point with x′ ≤ ``x``."""
    value = at(source, algorithm, x).per_run
    return Measure(
        source, algorithm, f"cost at x={x:g}", lambda c: None if (v := value(c)) is None else -v
    )


def metric(source: str, algorithm: str, name: str, label: str | None = None) -> Measure:
    """A per-run metric the cell stored (``win_rate``, ``steps_to_optimal``, …)."""

    def value(cell: StoredCell) -> float | None:
        v = cell.metrics.get(name)
        return None if v is None or isinstance(v, str) else float(v)

    return Measure(source, algorithm, label or name, value)


def solved_at(source: str, algorithm: str) -> Measure:
    """Episodes until the run's curve first reaches the solved return (median; never counts
    as more than any budget)."""

    def value(cell: StoredCell) -> float:
        v = cell.metrics.get("episodes_to_threshold")
        return NEVER if v is None else float(v)

    return Measure(source, algorithm, "episodes to solved (median)", value, "median")


def first_solved(source: str, algorithm: str) -> Measure:
    """The first experience episode whose return reaches the solved return (median; never
    counts as more than any budget); undefined for a run that did not record it (a cell
    made before the metric existed, or under ``value=incumbent``)."""

    def value(cell: StoredCell) -> float | None:
        if "first_solved_episode" not in cell.metrics:
            return None
        v = cell.metrics["first_solved_episode"]
        return NEVER if v is None else float(v)

    return Measure(source, algorithm, "first solving episode (median)", value, "median")


def improvement(source: str, algorithm: str) -> Measure:
    """Each run's last curve value minus its first."""
    return Measure(
        source,
        algorithm,
        "improvement (last - first value)",
        lambda c: c.rows[-1][1] - c.rows[0][1] if len(c.rows) > 1 else None,
    )


def normalised(source: str, algorithm: str, x: float | None = None) -> Measure:
    """(value − random policies' return) / (expert's return − random policies' return) of
    each run, at its last point (or at x′ ≤ ``x``): 0 is the prior's policies, 1 the expert."""
    raw = final(source, algorithm).per_run if x is None else at(source, algorithm, x).per_run

    def value(cell: StoredCell) -> float | None:
        v, top = raw(cell), cell.metrics.get("expert_return")
        bottom = cell.metrics.get("random_policy_return")
        if v is None or top is None or bottom is None or top == bottom:
            return None
        return (v - float(bottom)) / (float(top) - float(bottom))

    where = "final" if x is None else f"x={x:g}"
    return Measure(source, algorithm, f"normalised return ({where})", value)


def per_run(source: str, algorithm: str, label: str, fn: Callable[[StoredCell], Any]) -> Measure:
    """Any number of a run: ``fn(cell)``, e.g. 1.0 where its roles are as the thesis says."""
    return Measure(source, algorithm, label, fn)


# ------------------------------------------------------------------------------- checks


@dataclass(frozen=True)
class Estimate:
    """A measure across runs: the statistic, its 95% interval and the runs behind it."""

    value: float
    low: float
    high: float
    runs: int
    statistic: str

    def text(self) -> str:
        def fmt(v: float) -> str:
            return "never" if v >= NEVER else f"{v:.3g}"

        return f"{fmt(self.value)} [{fmt(self.low)}, {fmt(self.high)}] ({_runs(self.runs)})"


def estimate(measure: Measure, cells: Sequence[StoredCell]) -> Estimate | None:
    """The statistic of ``measure`` over ``cells`` (its defined values) with its interval."""
    values = [float(v) for c in cells if (v := measure.per_run(c)) is not None]
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return None
    centre = float(np.median(values)) if measure.statistic == "median" else iqm(values)
    low, high = stratified_bootstrap_interval(values, statistic=measure.statistic)
    return Estimate(centre, low, high, len(values), measure.statistic)


@dataclass(frozen=True)
class Check:
    """One part of a claim's predicate: ``left`` in ``relation`` to ``right``.

    Relations: ``>=`` / ``<=`` compare the statistic with ``factor × right`` (a number, or
    the other measure's statistic); ``better`` (``worse``) asks the left statistic to lie
    above (below) the right measure's whole interval; ``comparable`` asks the two
    intervals to overlap; ``not below`` asks the right statistic not to lie above the left
    interval.
    """

    left: Measure
    relation: Relation
    right: float | Measure
    factor: float = 1.0

    @property
    def sources(self) -> tuple[str, ...]:
        right = (self.right.source,) if isinstance(self.right, Measure) else ()
        return (self.left.source, *right)

    def describe(self) -> str:
        left = f"{self.left.source}: {self.left.algorithm} {self.left.label}"
        if isinstance(self.right, Measure):
            right = f"{self.right.algorithm} {self.right.label}"
            if self.right.source != self.left.source:
                right += f" ({self.right.source})"
        else:
            right = f"{self.right:g}"
        scale = f"{self.factor:g} × " if self.factor != 1.0 else ""
        return f"{left} {self.relation} {scale}{right}"

    def evaluate(self, data: Mapping[str, Mapping[str, Sequence[StoredCell]]]) -> Part:
        """Whether the part holds on ``data`` (source → algorithm → cells), with numbers."""
        left = _estimate(self.left, data)
        right = _estimate(self.right, data) if isinstance(self.right, Measure) else self.right
        if left is None or right is None:
            missing = self.left if left is None else self.right
            assert isinstance(missing, Measure)
            return Part(
                self.describe(), None, f"no runs of {missing.algorithm} in {missing.source}"
            )
        ours = f"{left.text()}"
        if isinstance(right, Estimate):
            ours += f" vs {right.text()}"
            target = self.factor * right.value
        else:
            target = self.factor * right
        holds = {
            ">=": lambda: left.value >= target,
            "<=": lambda: left.value <= target,
            "better": lambda: isinstance(right, Estimate) and left.value > right.high,
            "worse": lambda: isinstance(right, Estimate) and left.value < right.low,
            "comparable": lambda: (
                isinstance(right, Estimate) and left.low <= right.high and right.low <= left.high
            ),
            "not below": lambda: left.high >= target,
        }[self.relation]()
        return Part(self.describe(), bool(holds), ours)


@dataclass(frozen=True)
class NotBelowAtEveryX:
    """``left`` is not below ``right`` at any x of the curve both have: at every common x,
    the right algorithm's IQM does not lie above the left one's interval (no negative
    transfer)."""

    source: str
    left: str
    right: str

    @property
    def sources(self) -> tuple[str, ...]:
        return (self.source,)

    def describe(self) -> str:
        return f"{self.source}: {self.left} not below {self.right} at every x"

    def evaluate(self, data: Mapping[str, Mapping[str, Sequence[StoredCell]]]) -> Part:
        cells = data.get(self.source, {})
        if not cells.get(self.left) or not cells.get(self.right):
            missing = self.left if not cells.get(self.left) else self.right
            return Part(self.describe(), None, f"no runs of {missing} in {self.source}")
        xs = sorted(
            {x for c in cells[self.left] for x, _ in c.rows}
            & {x for c in cells[self.right] for x, _ in c.rows}
        )
        worst: tuple[float, float, Estimate, Estimate] | None = None
        for x in xs:
            a = estimate(_exactly_at(self.source, self.left, x), cells[self.left])
            b = estimate(_exactly_at(self.source, self.right, x), cells[self.right])
            if a is None or b is None:
                continue
            gap = a.high - b.value
            if worst is None or gap < worst[0]:
                worst = (gap, x, a, b)
        if worst is None:
            return Part(self.describe(), None, "no common curve points")
        gap, x, a, b = worst
        ours = f"closest at x={x:g}: {a.text()} vs {b.text()} ({len(xs)} points)"
        return Part(self.describe(), gap >= 0, ours)


def _exactly_at(source: str, algorithm: str, x: float) -> Measure:
    return Measure(source, algorithm, f"value at x={x:g}", lambda c: dict(c.rows).get(x), "iqm")


def _estimate(
    measure: Measure, data: Mapping[str, Mapping[str, Sequence[StoredCell]]]
) -> Estimate | None:
    return estimate(measure, data.get(measure.source, {}).get(measure.algorithm, ()))


@dataclass(frozen=True)
class Part:
    """A part of a claim as evaluated: what it asks, whether it holds (None: no data), the
    numbers."""

    check: str
    holds: bool | None
    ours: str


@dataclass(frozen=True)
class Claim:
    """A claim of the thesis, checkable on results.

    Attributes:
        id: ``3a`` etc. (chapter, letter).
        section: where the thesis says it (``sec. 5.3.4``).
        thesis: the thesis's sentence(s), quoted.
        metric: what is measured, in words.
        predicate: the test, in words (the :class:`Check` parts say it exactly).
        checks: the parts; all must hold.
    """

    id: str
    section: str
    thesis: str
    metric: str
    predicate: str
    checks: tuple[Check | NotBelowAtEveryX, ...]

    @property
    def sources(self) -> tuple[str, ...]:
        """The figures and claim runs the claim rests on, in order of first use."""
        return tuple(dict.fromkeys(s for c in self.checks for s in c.sources))


@dataclass(frozen=True)
class Improvement:
    """A change of ours past the thesis's method, judged by the thesis's own claims.

    Each claim in ``claims`` is evaluated again, on results computed at each of its source
    figures' settings with ``settings`` over them: for ``fig3.5`` and
    ``class_params=posterior``, a directory ``fig3.5-<anything>`` whose config has both
    (``fig3.5-posterior``). Results at other settings do not stand for the change. The
    claims table's verdicts and counts stay on the thesis's method; these are shown apart.

    A change that can alter only some algorithms' results names them in ``affects``: the
    claim then reads those algorithms' cells from the changed directory and every other
    algorithm's from the figure's own results (``bo.acq.cma_start`` changes how MBOA's
    acquisition is maximised and nothing else, so fig5.6's q-cmac cells stand as they are).
    Both directories must be at scale for a verdict of reproduced.

    Attributes:
        settings: the config keys the change sets, over each source figure's settings.
        claims: ids of the claims it is judged by.
        why: what the change is, in a sentence.
        affects: the algorithms whose results the change can alter; empty (the default):
            every algorithm's results are read from the changed directory.
    """

    settings: Mapping[str, Any]
    claims: tuple[str, ...]
    why: str
    affects: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """The change as its keys: ``class_params=posterior``."""
        return " ".join(f"{k}={v}" for k, v in self.settings.items())

    @property
    def suffix(self) -> str:
        """The results directories' suffix its command writes: ``posterior``."""
        return "-".join(str(v) for v in self.settings.values())


# ------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class ResultsDir:
    """A results directory found on disk: its name, experiment, config and cells, and the
    (algorithm, run) of the cells a run has begun and saved in ``partial/``."""

    path: Path
    experiment: str
    config: dict[str, Any]
    cells: dict[str, list[StoredCell]]
    in_progress: tuple[tuple[str, int], ...] = ()

    @property
    def name(self) -> str:
        return self.path.name


def find_results(dirs: Iterable[Path | str]) -> list[ResultsDir]:
    """Every results directory in ``dirs``: each is one (it has a manifest) or holds some.

    Raises:
        ConfigError: a path that does not exist, is not a directory, or holds no results
            directory.
    """
    found: list[ResultsDir] = []
    for raw in dirs:
        root = Path(raw)
        if not root.is_dir():
            raise ConfigError(f"{root} is not a directory; expected a results directory")
        candidates = (
            [root]
            if (root / MANIFEST).exists()
            else sorted(p for p in root.iterdir() if (p / MANIFEST).exists())
        )
        if not candidates:
            raise ConfigError(
                f"{root} holds no results directory (no {MANIFEST} in it or its subdirectories)"
            )
        for path in candidates:
            store = ResultsStore(path)
            manifest = store.manifest()
            found.append(
                ResultsDir(
                    path,
                    str(manifest["experiment"]),
                    dict(manifest.get("config", {})),
                    group_by_algorithm(store.cells()),
                    tuple(store.begun_cells()),
                )
            )
    return found


def _flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def scale_gaps(spec: Figure, results: ResultsDir) -> list[str]:
    """How ``results`` falls short of ``spec``'s settings and runs (empty: at scale), and
    where it was computed under other values of the figure's remaining keys than the
    figure runs with today (a default changed since: ``bo.bbk_states='own' (now
    'pooled')``)."""
    below, superseded = _gaps(spec, results)
    return below + superseded


def _gaps(spec: Figure, results: ResultsDir) -> tuple[list[str], list[str]]:
    """(the runs and settings ``results`` falls short of ``spec`` by, the defaults it was
    computed under that have changed since), from one read of its stored config."""
    runs, settings, superseded = _gap_parts(spec, results)
    return runs + settings, superseded


def _gap_parts(spec: Figure, results: ResultsDir) -> tuple[list[str], list[str], list[str]]:
    """:func:`_gaps` with the run-count gap and the settings gaps apart."""
    config = _stored_config(spec, results)
    # "figure", not "thesis": some of a figure's settings are ours (a feature scale, a
    # planning discount), chosen where the thesis is silent.
    settings = [
        f"{key}={config.get(key)!r} (figure {value!r})"
        for key, value in spec.settings.items()
        if config.get(key) != value
    ]
    present = [len(results.cells[a]) for a in spec.algorithms if a in results.cells]
    runs = min(present) if present else 0
    short = [f"{_runs(runs)} (thesis {spec.runs})"] if runs < spec.runs else []
    return short, settings, _superseded(spec, config)


def _stored_config(spec: Figure, results: ResultsDir) -> dict[str, Any]:
    """``results``' config, flat, with the keys added since it was written at their old
    values (as the store reads it to resume)."""
    from bayesrl.experiments import registry

    added = registry.get_experiment(spec.experiment).added_keys
    return _flatten(with_added_keys(results.config, added))


def _superseded(spec: Figure, stored: Mapping[str, Any]) -> list[str]:
    """The keys outside ``spec.settings`` whose value in ``stored`` (a directory's flat
    config, from :func:`_stored_config`: keys added since it was written at their old
    values) is not the figure's config of today."""
    from bayesrl.experiments import registry
    from bayesrl.experiments.base import apply_settings, config_to_dict
    from bayesrl.utils import dumps_json

    experiment = registry.get_experiment(spec.experiment)
    today = apply_settings(experiment.default_config(), dict(spec.settings))
    current = _flatten(json.loads(dumps_json(config_to_dict(today))))
    return [
        f"{key}={stored.get(key)!r} (now {value!r})"
        for key, value in current.items()
        if key not in spec.settings
        and stored.get(key) != value
        and not (stored.get(key) is None and value == "nan")  # NaN stored as null once
    ]


def pick(spec: Figure, found: Sequence[ResultsDir]) -> ResultsDir | None:
    """The results directory standing for ``spec``: named ``spec.id`` or ``spec.id-*``, of
    its experiment; one with no finished cell only if no other has any (a run just
    started writes its manifest first), then at scale first, then one with the figure's
    settings and today's defaults (fewer runs of the figure's experiment beat more runs of
    another), then most cells, then by name."""
    matching = [
        r
        for r in found
        if r.experiment == spec.experiment
        and (r.name == spec.id or r.name.startswith(f"{spec.id}-"))
    ]
    if not matching:
        return None

    def key(r: ResultsDir) -> tuple[bool, bool, bool, int, str]:
        cells = sum(len(c) for c in r.cells.values())
        short, settings, superseded = _gap_parts(spec, r)
        other = bool(settings or superseded)
        return (cells == 0, bool(short) or other, other, -cells, r.name)

    return min(matching, key=key)


# ---------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class SourceStatus:
    """Where a claim's source was found and at what scale."""

    id: str
    directory: str | None
    gaps: tuple[str, ...]
    command: str
    in_progress: tuple[tuple[str, int], ...] = ()
    cells: int = 0
    """Finished cells of the source's algorithms in the directory."""
    cell_seconds: float = 0.0
    """The sum of those cells' wall times (a resumed cell's across its sessions): what the
    results cost, run one cell at a time."""

    def text(self) -> str:
        if self.directory is None:
            return f"{self.id}: not run (`{self.command}`)"
        scale = "at the thesis's scale" if not self.gaps else "below scale: " + "; ".join(self.gaps)
        cost = f"; {self.cells} cells, {_duration(self.cell_seconds)} of cell wall time"
        names = ", ".join(f"{algorithm} run {run}" for algorithm, run in self.in_progress)
        begun = f"; begun, not counted: {names}" if names else ""
        return f"{self.id}: {self.directory}, {scale}{cost}{begun}"


def _runs(n: int) -> str:
    return f"{n} run" if n == 1 else f"{n} runs"


def _duration(seconds: float) -> str:
    """``seconds`` in the unit a reader takes in: 45 s, 12 min, 3.4 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


@dataclass(frozen=True)
class ClaimResult:
    """A claim evaluated on the results found."""

    claim: Claim
    verdict: Verdict
    parts: tuple[Part, ...]
    sources: tuple[SourceStatus, ...]


@dataclass(frozen=True)
class ImprovementResult:
    """An improvement's claims, each evaluated on the results at the changed settings."""

    improvement: Improvement
    results: tuple[ClaimResult, ...]


def claim_specs() -> tuple[list[Claim], dict[str, Figure]]:
    """Every declared claim (ordered by chapter and letter) and every source they may rest
    on: the thesis figures and the experiment modules' ``CLAIM_RUNS``."""
    from bayesrl.experiments import registry

    claims: list[Claim] = []
    specs: dict[str, Figure] = dict(registry.figures())
    for module in _experiment_modules():
        claims.extend(getattr(module, "CLAIMS", ()))
        specs.update({f.id: f for f in getattr(module, "CLAIM_RUNS", ())})

    def order(claim: Claim) -> tuple[int, str]:
        digits = "".join(ch for ch in claim.id if ch.isdigit())
        return int(digits or 0), claim.id

    return sorted(claims, key=order), specs


def _experiment_modules() -> list[Any]:
    import bayesrl.experiments as package

    return [
        importlib.import_module(f"{package.__name__}.{info.name}")
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name)
    ]


def improvement_specs() -> list[Improvement]:
    """Every declared improvement: the experiment modules' ``IMPROVEMENTS``.

    Raises:
        ConfigError: one judged by a claim that is not declared (a declaration error).
    """
    claims, specs = claim_specs()
    by_id = {c.id: c for c in claims}
    out: list[Improvement] = []
    for module in _experiment_modules():
        for improvement in getattr(module, "IMPROVEMENTS", ()):
            unknown = [c for c in improvement.claims if c not in by_id]
            if unknown:
                raise ConfigError(
                    f"improvement {improvement.name} names unknown claims {unknown}; "
                    f"expected some of {sorted(by_id)}"
                )
            algorithms = {
                a
                for c in improvement.claims
                for source in by_id[c].sources
                for a in specs[source].algorithms
            }
            stray = [a for a in improvement.affects if a not in algorithms]
            if stray:
                raise ConfigError(
                    f"improvement {improvement.name} affects {stray}, which none of its "
                    f"claims' figures runs; expected some of {sorted(algorithms)}"
                )
            out.append(improvement)
    return out


def _command(spec: Figure, registry_ids: Iterable[str], suffix: str | None = None) -> str:
    """The command that makes ``spec``'s results (``suffix``: a changed figure's, written to
    ``results/<id>-<suffix>``)."""
    if spec.id in set(registry_ids) and suffix is None:
        return f"bayesrl reproduce {spec.id} --out results/{spec.id}"
    settings = " ".join(f"--set {k}={v}" for k, v in spec.settings.items())
    out = spec.id if suffix is None else f"{spec.id}-{suffix}"
    return (
        f"bayesrl run {spec.experiment} --algorithms {','.join(spec.algorithms)} "
        f"--runs {spec.runs} {settings} --out results/{out}"
    )


def evaluate_claims(dirs: Iterable[Path | str]) -> list[ClaimResult]:
    """Every claim evaluated on the results directories in ``dirs``.

    Raises:
        ConfigError: a bad directory (see :func:`find_results`), or a claim resting on an
            unknown source (a declaration error).
    """
    return evaluate_all(dirs)[0]


def evaluate_improvements(dirs: Iterable[Path | str]) -> list[ImprovementResult]:
    """Every declared :class:`Improvement`, its claims evaluated on the results in ``dirs``
    at the changed settings.

    Raises:
        ConfigError: as :func:`evaluate_claims`, or see :func:`improvement_specs`.
    """
    return evaluate_all(dirs)[1]


def evaluate_all(
    dirs: Iterable[Path | str],
) -> tuple[list[ClaimResult], list[ImprovementResult]]:
    """:func:`evaluate_claims` and :func:`evaluate_improvements` from one read of ``dirs``."""
    found = find_results(dirs)
    claims, specs = claim_specs()
    by_id = {c.id: c for c in claims}
    return [_evaluate(claim, specs, found) for claim in claims], [
        ImprovementResult(
            improvement,
            tuple(_evaluate(by_id[i], specs, found, improvement) for i in improvement.claims),
        )
        for improvement in improvement_specs()
    ]


def _evaluate(
    claim: Claim,
    specs: Mapping[str, Figure],
    found: Sequence[ResultsDir],
    improvement: Improvement | None = None,
) -> ClaimResult:
    """``claim`` on ``found``; with ``improvement``, on the results at each source's
    settings with the improvement's over them, and only those."""
    from bayesrl.experiments import registry

    data: dict[str, dict[str, list[StoredCell]]] = {}
    statuses = []
    tested = False  # some results at the improvement's changed settings were found
    for source in claim.sources:
        if source not in specs:
            raise ConfigError(f"claim {claim.id} rests on unknown source {source!r}")
        for spec, changed, label in _source_parts(specs[source], improvement):
            suffix = improvement.suffix if changed and improvement is not None else None
            chosen = pick(spec, found)
            if changed and chosen is not None and _gap_parts(spec, chosen)[1]:
                chosen = None  # at other settings: it does not test the change
            command = _command(spec, registry.figures(), suffix)
            if chosen is None:
                statuses.append(SourceStatus(label, None, (), command))
                continue
            tested = tested or changed
            cells = data.setdefault(source, {})
            cells.update({a: c for a, c in chosen.cells.items() if a in spec.algorithms})
            counted = [c for a in spec.algorithms for c in chosen.cells.get(a, ())]
            statuses.append(
                SourceStatus(
                    label,
                    chosen.name,
                    tuple(scale_gaps(spec, chosen)),
                    command,
                    tuple(c for c in chosen.in_progress if c[0] in spec.algorithms),
                    len(counted),
                    sum(c.wall_time for c in counted),
                )
            )
    parts = tuple(check.evaluate(data) for check in claim.checks)
    if improvement is not None and not tested:
        # The figure's own results alone say nothing of the change.
        return ClaimResult(claim, "not run", parts, tuple(statuses))
    return ClaimResult(claim, _verdict(parts, statuses), parts, tuple(statuses))


def _source_parts(spec: Figure, improvement: Improvement | None) -> list[tuple[Figure, bool, str]]:
    """Where a claim reads ``spec``'s results from, as (the spec to pick a directory for,
    whether it is at the improvement's changed settings, the label its status is shown
    under): the figure itself; with ``improvement``, the figure at the changed settings;
    with an improvement that ``affects`` some algorithms only, those at the changed settings
    and the rest from the figure's own results."""
    if improvement is None:
        return [(spec, False, spec.id)]
    changed = dataclasses.replace(spec, settings={**spec.settings, **improvement.settings})
    if not improvement.affects:
        return [(changed, True, spec.id)]
    altered = tuple(a for a in spec.algorithms if a in improvement.affects)
    kept = tuple(a for a in spec.algorithms if a not in improvement.affects)
    if not altered:
        return [(spec, False, spec.id)]  # none of its algorithms is changed
    if not kept:
        return [(changed, True, spec.id)]
    return [
        (
            dataclasses.replace(changed, algorithms=altered),
            True,
            f"{spec.id} ({', '.join(altered)})",
        ),
        (
            dataclasses.replace(spec, algorithms=kept),
            False,
            f"{spec.id} (all but {', '.join(altered)})",
        ),
    ]


def _verdict(parts: Sequence[Part], statuses: Sequence[SourceStatus]) -> Verdict:
    known = [p.holds for p in parts if p.holds is not None]
    if not known:
        return "not run"
    if not any(known):
        return "not reproduced"
    complete = len(known) == len(parts) and all(known)
    at_scale = all(s.directory is not None and not s.gaps for s in statuses)
    return "reproduced" if complete and at_scale else "partial"


# ----------------------------------------------------------------------------- rendering


def _shown(result: ClaimResult) -> list[Part]:
    """The parts worth a line: those with results (all, if none has), so a claim whose
    figures were not run says so once in its sources."""
    shown = [p for p in result.parts if p.holds is not None]
    return shown or list(result.parts[:1])


def _mark(holds: bool | None) -> str:
    return {True: "holds", False: "fails", None: "not run"}[holds]


def render_text(
    results: Sequence[ClaimResult], improvements: Sequence[ImprovementResult] = ()
) -> str:
    """The table ``bayesrl claims`` prints: claim | thesis | ours | verdict, then the parts
    and the results each claim rests on; then each improvement's claims, apart."""
    lines = [f"{'claim':<6}| {'verdict':<15}| thesis"]
    for r in results:
        c = r.claim
        lines.append(f"{c.id:<6}| {r.verdict:<15}| {c.section}, {', '.join(c.sources)}: {c.thesis}")
        lines.append(f"{'':<6}|   metric: {c.metric}; predicate: {c.predicate}")
        lines += _detail_lines(r)
    counts = {v: sum(r.verdict == v for r in results) for v in _VERDICTS}
    lines.append(f"\n{len(results)} claims: " + ", ".join(f"{n} {v}" for v, n in counts.items()))
    if improvements:
        lines.append(f"\n{_BEYOND} (the counts above are the thesis's method):")
    for imp in improvements:
        lines.append(f"\n{imp.improvement.name}: {imp.improvement.why}")
        for r in imp.results:
            lines.append(f"{r.claim.id:<6}| {r.verdict:<15}|")
            lines += _detail_lines(r)
    return "\n".join(lines)


def _detail_lines(result: ClaimResult) -> list[str]:
    """A claim's parts with results, then the results it rests on, as table lines."""
    parts = [f"{'':<6}|   ours [{_mark(p.holds)}] {p.check}: {p.ours}" for p in _shown(result)]
    return parts + [f"{'':<6}|   rests on {s.text()}" for s in result.sources]


_BEYOND = "Beyond the thesis's method: changes of ours, judged by the thesis's claims"


_VERDICTS: tuple[Verdict, ...] = ("reproduced", "partial", "not reproduced", "not run")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _ours(result: ClaimResult) -> str:
    if result.verdict == "not run":
        return "not run"
    return "<br>".join(f"{_mark(p.holds)}: {p.check}: {p.ours}" for p in _shown(result))


def render_markdown(
    results: Sequence[ClaimResult],
    command: str,
    improvements: Sequence[ImprovementResult] = (),
) -> str:
    """``docs/reproduction.md``: one row per claim, then each claim's parts and sources;
    then each improvement's claims, with the results they rest on."""
    counts = ", ".join(f"{sum(r.verdict == v for r in results)} {v}" for v in _VERDICTS)
    out = [
        "# Reproduction of the thesis's claims",
        "",
        f"Generated by `{command}` from the committed `results/`; do not edit by hand",
        "(`tests/experiments/test_claims.py` checks that it is current). Each number is the",
        "interquartile mean across runs (median for episode counts) with its stratified-",
        "bootstrap 95% interval and the runs it rests on; see `bayesrl.experiments.claims`",
        "for the verdicts' meaning.",
        "",
        f"**{len(results)} claims**: {counts}.",
        "",
        "| claim | thesis | ours | verdict |",
        "|---|---|---|---|",
    ]
    for r in results:
        c = r.claim
        thesis = f"{c.section} ({', '.join(c.sources)}): “{c.thesis}”"
        out.append(f"| {c.id} | {_cell(thesis)} | {_cell(_ours(r))} | {r.verdict} |")
    out += ["", "## Metrics, predicates and the results behind them", ""]
    for r in results:
        c = r.claim
        out.append(f"- **{c.id}** — metric: {c.metric}. Predicate: {c.predicate}.")
        out += [f"  - {_cell(s.text())}" for s in r.sources]
    if improvements:
        out += [
            "",
            "## Beyond the thesis's method",
            "",
            "Changes of ours, each judged by the thesis's own claims on results computed at",
            "the claim's figure settings with the change over them (the counts above are the",
            "thesis's method). See `bayesrl.experiments.claims.Improvement`.",
            "",
            "| change | claim | ours | verdict |",
            "|---|---|---|---|",
        ]
        for imp in improvements:
            change = f"`{imp.improvement.name}`"
            for r in imp.results:
                out.append(f"| {_cell(change)} | {r.claim.id} | {_cell(_ours(r))} | {r.verdict} |")
        out.append("")
        for imp in improvements:
            out.append(f"- **`{imp.improvement.name}`** — {_cell(imp.improvement.why)}.")
            for r in imp.results:
                out += [f"  - {r.claim.id}: {_cell(s.text())}" for s in r.sources]
    return "\n".join(out) + "\n"


def default_results_dir() -> Path:
    """The repository's ``results/`` (next to ``src/`` in a source checkout)."""
    return Path(__file__).resolve().parents[3] / "results"


def tracked_copy(directory: Path | str, dest: Path | str) -> Path:
    """Copy the files of ``directory`` that git tracks, as its index holds them, into ``dest``.

    Returns ``dest``'s copy of ``directory`` (the same path below the repository's root).
    What it is for: ``bayesrl claims --tracked`` reads the results as committed (or staged),
    so that a figure run still writing its cells beside them changes nothing. A cell git
    does not know, or a change not yet staged, is left out.

    Raises:
        ConfigError: ``directory`` is not inside a git work tree, or git is not installed.
    """
    directory = Path(directory).resolve()

    def git(*args: str, stdin: bytes | None = None) -> bytes:
        try:
            done = subprocess.run(
                ["git", "-C", str(directory), *args], input=stdin, capture_output=True, check=True
            )
        except FileNotFoundError:
            raise ConfigError("--tracked needs git, which is not installed") from None
        except subprocess.CalledProcessError as err:
            message = err.stderr.decode(errors="replace").strip()
            raise ConfigError(
                f"--tracked needs {directory} inside a git work tree: {message}"
            ) from None
        return done.stdout

    root = Path(git("rev-parse", "--show-toplevel").decode().strip())
    # Both read paths relative to ``directory``; checkout-index writes each below the
    # prefix at its path from the repository's root.
    files = git("ls-files", "-z", "--", ".")
    git("checkout-index", "--stdin", "-z", f"--prefix={Path(dest).resolve()}/", stdin=files)
    return Path(dest) / directory.relative_to(root)


__all__ = [
    "Check",
    "Claim",
    "ClaimResult",
    "Improvement",
    "ImprovementResult",
    "Measure",
    "NotBelowAtEveryX",
    "at",
    "cost_at",
    "default_results_dir",
    "evaluate_all",
    "evaluate_claims",
    "evaluate_improvements",
    "final",
    "first_solved",
    "improvement",
    "improvement_specs",
    "metric",
    "normalised",
    "per_run",
    "render_markdown",
    "render_text",
    "solved_at",
    "tracked_copy",
]
