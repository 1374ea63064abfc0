"""A person as the expert of ch. 6: preference queries answered with buttons in Jupyter.

:class:`HumanExpert` puts a :class:`~bayesrl.policies.preference.learning.PreferenceDialogue`
(the learner of sec. 6.3, split where the expert answers) behind an ipywidgets panel: each
query shows its two trajectories side by side from their common start state
(:mod:`~bayesrl.policies.preference.pictures`), the person answers *left*, *right* or
*can't tell*, the posterior is refitted, and the posterior's diagnostics and what the current
MAP policy does are redrawn below. A widget's clicks arrive whenever the person likes, so the
loop does not run on its own: each answer advances it by one query.

Every answer is appended to a JSON-lines session file before the posterior is refitted: the
first line holds the session (domain, strategy, settings, seed), each further line one
answer. A dialogue given the same answers in the same order draws the same queries and
posteriors, so :meth:`HumanExpert.resume` rebuilds a closed session by replaying its file
(one posterior update per informative answer) and checks on the way that every replayed
query starts where the recorded one did.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bayesrl.envs.rollout import rollout_from
from bayesrl.inference.preference import SamplerSettings
from bayesrl.models.preference import TrajectoryPreferenceQuery
from bayesrl.policies.preference.domains import PreferenceDomain, evaluate_policy, make_domain
from bayesrl.policies.preference.expert import AutomatedExpert
from bayesrl.policies.preference.learning import PreferenceCheckpoint, PreferenceDialogue
from bayesrl.policies.preference.pictures import (
    figure_png,
    query_animation,
    query_figure,
    trajectory_figure,
)
from bayesrl.policies.preference.queries import QuerySettings

#: The answers a person can give: the button label -> y of the likelihood (eq. 6.1; the left
#: trajectory is ξ_i, so y = 1 prefers it), None for no preference.
ANSWERS: dict[str, int | None] = {"left": 1, "right": 0, "can't tell": None}

SESSION_FORMAT = 1

Strategy = Literal["random", "qbd", "ebc"]


def settings_to_dict(settings: QuerySettings) -> dict[str, Any]:
    """``settings`` (with its sampler) as plain JSON values."""
    return dataclasses.asdict(settings)


#: Settings added after session files were first written, each with the value that replays
#: the files written before it (the learner of that time).
ADDED_SETTINGS: dict[str, Any] = {"ebc_ratio": "prior"}


def settings_from_dict(data: Mapping[str, Any]) -> QuerySettings:
    """The inverse of :func:`settings_to_dict`; a key of :data:`ADDED_SETTINGS` missing from
    ``data`` (a file older than the key) reads as its old value."""
    fields = {**ADDED_SETTINGS, **dict(data)}
    fields["sampler"] = SamplerSettings(**fields.get("sampler", {}))
    return QuerySettings(**fields)


class HumanExpert:
    """A person answering trajectory preference queries in a Jupyter widget (sec. 6.3).

    Display the object (the last expression of a cell) to show the panel. The person's answers
    reach the same learner the automated expert feeds in
    :func:`~bayesrl.policies.preference.learning.preference_learning`; every answer is saved
    to ``path`` as it comes. Code can answer too: :meth:`answer` takes a button label,
    :meth:`answer_with` lets an :class:`~bayesrl.policies.preference.expert.AutomatedExpert`
    stand in for the person (e.g. under the tests), and the buttons in :attr:`buttons` can be
    ``click()``-ed.

    Args:
        domain: the chapter-6 benchmark (:func:`~bayesrl.policies.preference.domains.make_domain`).
        path: the session file (JSON lines). If it exists it must hold this session (same
            domain, strategy, settings and seed): its answers are replayed; otherwise it is
            created.
        strategy: how queries are selected: ``random``, ``qbd`` or ``ebc``.
        settings: query selection and sampler settings.
        seed: seeds the learner; the session file records it.
        n_queries: stop asking after this many informative answers (None: no limit).
        animate: show each query as a GIF growing step by step instead of the frame strip.
        eval_episodes: episodes of the true task scoring the MAP policy in the panel (0: no
            score; the learner never sees it).
        min_look_seconds: button clicks sooner than this after a query appeared are ignored
            (clicks queued while the posterior was refitting would otherwise answer a query
            nobody has seen).

    Attributes:
        dialogue: the learner (posterior, D, the pending query).
        answers: the recorded answers, one dict per line of the session file after the first.
        buttons: the answer buttons by label (after the panel is built, see :attr:`widget`).
    """

    def __init__(
        self,
        domain: PreferenceDomain,
        path: str | Path,
        strategy: Strategy = "qbd",
        settings: QuerySettings | None = None,
        seed: int = 0,
        n_queries: int | None = None,
        animate: bool = False,
        eval_episodes: int = 5,
        min_look_seconds: float = 0.5,
    ) -> None:
        self.domain = domain
        self.path = Path(path)
        self.strategy: Strategy = strategy
        self.settings = QuerySettings() if settings is None else settings
        self.seed = int(seed)
        if n_queries is not None and n_queries < 1:
            raise ValueError(f"n_queries must be a positive integer or None, got {n_queries!r}")
        if eval_episodes < 0:
            raise ValueError(f"eval_episodes must be 0 or more, got {eval_episodes!r}")
        self.n_queries = n_queries
        self.animate = animate
        self.eval_episodes = int(eval_episodes)
        self.min_look_seconds = float(min_look_seconds)
        self.dialogue = PreferenceDialogue(
            domain, strategy, self.settings, np.random.default_rng(self.seed)
        )
        self.answers: list[dict[str, Any]] = []
        self.buttons: dict[str, Any] = {}
        self._widget: Any = None
        self._shown_at = 0.0
        # The panel's randomness (the MAP policy's start state and scores) is its own, so
        # looking at the panel never changes the learner's queries.
        self._show_start = domain.start_sampler(1, np.random.default_rng([self.seed, 1]))
        self._eval_seed = [self.seed, 2]
        header = self._header()
        if self.path.exists() and self.path.stat().st_size > 0:
            self._replay(header)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._append(header)
        if not self.done:
            self.dialogue.propose()

    # -- the session file ------------------------------------------------------------------
    def _header(self) -> dict[str, Any]:
        return {
            "kind": "session",
            "format": SESSION_FORMAT,
            "domain": self.domain.name,
            "K": self.domain.K,
            "horizon": self.domain.horizon,
            "strategy": self.strategy,
            "seed": self.seed,
            "settings": settings_to_dict(self.settings),
        }

    def _append(self, record: Mapping[str, Any]) -> None:
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()

    @staticmethod
    def read_session(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        """The header and the answers of a session file."""
        lines = [
            json.loads(line)
            for line in Path(path).read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
        if not lines or lines[0].get("kind") != "session":
            raise ValueError(f"{path} is not a HumanExpert session file (no session header line)")
        if lines[0].get("format") != SESSION_FORMAT:
            raise ValueError(
                f"{path} has session format {lines[0].get('format')!r}, expected {SESSION_FORMAT}"
            )
        return lines[0], lines[1:]

    @classmethod
    def resume(cls, path: str | Path, **options: Any) -> HumanExpert:
        """The session saved in ``path``, rebuilt by replaying its answers.

        ``options`` are the display options of the constructor (``n_queries``, ``animate``,
        ``eval_episodes``, ``min_look_seconds``); the learner comes from the file.
        """
        header, _ = cls.read_session(path)
        domain = make_domain(header["domain"], K=header["K"], horizon=header["horizon"])
        return cls(
            domain,
            path,
            strategy=header["strategy"],
            settings=settings_from_dict(header["settings"]),
            seed=header["seed"],
            **options,
        )

    def _replay(self, header: dict[str, Any]) -> None:
        saved, answers = self.read_session(self.path)
        if isinstance(saved.get("settings"), dict):  # as this version reads them
            saved = {**saved, "settings": settings_to_dict(settings_from_dict(saved["settings"]))}
        differ = sorted(k for k in header if saved.get(k) != header[k])
        if differ:
            detail = ", ".join(f"{k}: file {saved.get(k)!r}, given {header[k]!r}" for k in differ)
            raise ValueError(
                f"{self.path} holds another session ({detail}); use HumanExpert.resume(path) "
                "to continue it or another path to start a new one"
            )
        for number, record in enumerate(answers, start=2):
            if record.get("answer") not in ANSWERS:
                raise ValueError(
                    f"{self.path} line {number}: answer {record.get('answer')!r} is not one of "
                    f"{', '.join(map(repr, ANSWERS))}"
                )
            query = self.dialogue.propose()
            if not np.allclose(query.start, record["start"], rtol=1e-9, atol=1e-12):
                raise ValueError(
                    f"{self.path} line {number}: the replayed query starts at "
                    f"{query.start.tolist()}, the recorded one at {record['start']}; the file "
                    "was written by another version of the learner and cannot be replayed"
                )
            self.dialogue.answer(ANSWERS[record["answer"]])
            self.answers.append(record)

    # -- answering ---------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        """True once ``n_queries`` informative answers are in."""
        return self.n_queries is not None and len(self.dialogue.responses) >= self.n_queries

    @property
    def query(self) -> TrajectoryPreferenceQuery | None:
        """The query on screen (None when done)."""
        return self.dialogue.pending

    @property
    def checkpoint(self) -> PreferenceCheckpoint:
        """The learner after the last informative answer."""
        return self.dialogue.checkpoint

    def answer(self, label: str) -> PreferenceCheckpoint:
        """Answer the query on screen with a button label (:data:`ANSWERS`) and refit.

        The answer is appended to the session file before the posterior is refitted, so it
        survives the notebook closing during the refit.
        """
        if label not in ANSWERS:
            raise ValueError(
                f"answer must be one of {', '.join(map(repr, ANSWERS))}, got {label!r}"
            )
        if self.done or self.dialogue.pending is None:
            raise RuntimeError(f"the session is done: {self.n_queries} queries answered")
        query = self.dialogue.pending
        record = {
            "kind": "answer",
            "query": len(self.answers) + 1,
            "answer": label,
            "y": ANSWERS[label],
            "start": query.start.tolist(),
            "time": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        self._append(record)
        self.answers.append(record)
        self._set_busy(True)
        try:
            checkpoint = self.dialogue.answer(ANSWERS[label])
            if not self.done:
                self.dialogue.propose()
        finally:
            self._set_busy(False)
        self._refresh()
        return checkpoint

    def answer_with(
        self, expert: AutomatedExpert, n: int, rng: np.random.Generator | None = None
    ) -> PreferenceCheckpoint:
        """Let ``expert`` answer the next ``n`` queries through :meth:`answer`.

        Its answers are saved like a person's; its randomness is ``rng`` (default seeded from
        the session's seed), never the learner's.
        """
        rng = np.random.default_rng([self.seed, 3]) if rng is None else rng
        for _ in range(n):
            if self.done or self.dialogue.pending is None:
                break
            y = expert.answer(self.dialogue.pending, rng)
            self.answer("left" if y == 1 else "right")
        return self.checkpoint

    # -- the panel ---------------------------------------------------------------------------
    @property
    def widget(self) -> Any:
        """The ipywidgets panel: the query, the buttons, then the posterior and MAP policy."""
        if self._widget is None:
            self._widget = self._build()
            self._refresh()
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)

    def _build(self) -> Any:
        try:
            import ipywidgets as w
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError(
                "HumanExpert's panel needs ipywidgets: pip install 'bayesrl[lab]'"
            ) from err
        target = self.domain.core.preference_task
        hint = target.description if target is not None else ""
        self._title = w.HTML()
        self._hint = w.HTML(
            f"<i>Which trajectory looks more like the behaviour you want?</i> "
            f"(the automated expert's target: {hint})"
            if hint
            else "<i>Which trajectory looks more like the behaviour you want?</i>"
        )
        self._query_image = w.Image(format="gif" if self.animate else "png")
        self.buttons = {
            label: w.Button(description=label, layout=w.Layout(width="30%"))
            for label in ("left", "can't tell", "right")
        }
        for label, button in self.buttons.items():
            button.on_click(self._clicked(label))
        self._status = w.HTML()
        self._summary = w.HTML()
        self._map_image = w.Image(format="png")
        return w.VBox(
            [
                self._title,
                self._hint,
                self._query_image,
                w.HBox(list(self.buttons.values())),
                self._status,
                w.HTML("<b>Posterior and current MAP policy</b>"),
                self._summary,
                self._map_image,
            ]
        )

    def _clicked(self, label: str) -> Callable[[Any], None]:
        def on_click(_: Any) -> None:
            if time.monotonic() - self._shown_at < self.min_look_seconds:
                return
            self.answer(label)

        return on_click

    def _set_busy(self, busy: bool) -> None:
        if self._widget is None:
            return
        for button in self.buttons.values():
            button.disabled = busy or self.done
        self._status.value = "refitting the posterior…" if busy else ""

    def _refresh(self) -> None:
        """Redraw the query on screen and the posterior summary below."""
        if self._widget is None:
            return
        names = self.domain.core.observation_names
        informative = len(self.dialogue.responses)
        query = self.dialogue.pending
        if query is None:
            self._title.value = f"<b>Done: {informative} answered queries.</b>"
            self._query_image.value = b""
        else:
            title = f"query {len(self.answers) + 1} ({self.strategy})"
            self._title.value = f"<b>{title}</b>: both trajectories start from the same state."
            if self.animate:
                self._query_image.value = query_animation(query, names, title)
            else:
                self._query_image.value = figure_png(query_figure(query, names, title))
        for button in self.buttons.values():
            button.disabled = self.done
        self._summary.value = self.summary_html()
        self._map_image.value = figure_png(self.map_figure())
        self._shown_at = time.monotonic()

    def summary_html(self) -> str:
        """The panel's posterior summary: data, the last update's diagnostics, the MAP's score."""
        cp = self.checkpoint
        ties = sum(1 for a in self.answers if a["y"] is None)
        rows = [
            (
                "answered queries (informative / can't tell)",
                f"{len(self.dialogue.responses)} / {ties}",
            )
        ]
        if cp.diagnostics is not None:
            d = cp.diagnostics
            rows += [
                ("max R-hat", f"{d.r_hat_max:.3f}"),
                ("min bulk ESS", f"{d.ess_bulk_min:.0f}"),
                ("divergences", f"{d.divergences}"),
                ("last refit", f"{d.seconds:.1f} s"),
            ]
        sd = self.dialogue.posterior.samples.std(axis=0)
        rows.append(("posterior sd of θ (mean over dims)", f"{sd.mean():.3f}"))
        if self.eval_episodes:
            value = evaluate_policy(
                self.domain,
                cp.theta_map,
                self.eval_episodes,
                np.random.default_rng(self._eval_seed),
            )
            rows.append((f"MAP policy's return ({self.eval_episodes} episodes)", f"{value:.1f}"))
        body = "".join(f"<tr><td>{k}</td><td>{v}</td></tr>" for k, v in rows)
        return f"<table>{body}</table>"

    def map_figure(self) -> Any:
        """The current MAP policy's trajectory over the evaluation horizon from a fixed start."""
        traj = rollout_from(
            self.domain.core,
            self.domain.policy,
            self.checkpoint.theta_map[None],
            self._show_start,
            self.domain.horizon,
            np.random.default_rng(self._eval_seed),
        )
        steps = int(traj.mask[0].sum())
        return trajectory_figure(
            traj.observations[0, : steps + 1],
            self.domain.core.observation_names,
            f"MAP policy after {self.checkpoint.n_queries} answers, from a fixed start",
        )


__all__ = ["ANSWERS", "HumanExpert", "settings_from_dict", "settings_to_dict"]
