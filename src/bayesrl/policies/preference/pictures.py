"""Pictures of a trajectory preference query (sec. 6.1) for a person to judge.

Drawn from the query's own arrays, so they work for every chapter-6 domain: each column is
one trajectory (ξ_i left, ξ_j right), each row one observed state variable or action
component against the step, with both columns on the same axes so a person compares like
with like; the common start state is the first point of every panel. :func:`query_figure`
is the frame strip (the whole trajectories at once), :func:`query_animation` the same
panels growing one step per frame, as a GIF. Both use Matplotlib's object API (no pyplot
state), so they draw the same in a notebook, a test or a headless process.
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from bayesrl.models.preference import TrajectoryPreferenceQuery
from bayesrl.utils import FloatArray

#: Column titles: the answer buttons of :class:`~bayesrl.policies.preference.human.HumanExpert`.
SIDES = ("left", "right")


def _rows(
    query: TrajectoryPreferenceQuery, observation_names: Sequence[str]
) -> list[tuple[str, FloatArray, FloatArray]]:
    """(name, ξ_i values, ξ_j values) of every panel row: states on 0..K, actions on 0..K-1."""
    obs_dim, act_dim = query.obs_i.shape[1], query.act_i.shape[1]
    if len(observation_names) != obs_dim:
        raise ValueError(
            f"observation_names must name the query's {obs_dim} observed state variables, "
            f"got {len(observation_names)}: {tuple(observation_names)}"
        )
    rows = [
        (name, query.obs_i[:, c], query.obs_j[:, c]) for c, name in enumerate(observation_names)
    ]
    for c in range(act_dim):
        name = "action" if act_dim == 1 else f"action[{c}]"
        rows.append((name, query.act_i[:, c], query.act_j[:, c]))
    return rows


def _limits(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    lo, hi = float(min(a.min(), b.min())), float(max(a.max(), b.max()))
    pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
    return lo - pad, hi + pad


def _panels(
    query: TrajectoryPreferenceQuery, observation_names: Sequence[str], title: str, width: float
) -> tuple[Figure, list[tuple[Axes, Axes, str, FloatArray, FloatArray]]]:
    rows = _rows(query, observation_names)
    fig = Figure(figsize=(width, 0.2 + 1.15 * len(rows)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(rows), 2, sharex=True, squeeze=False))
    panels = []
    for r, (name, left, right) in enumerate(rows):
        ylim = _limits(left, right)
        for ax in axes[r]:
            ax.set_xlim(-0.5, query.K + 0.5)
            ax.set_ylim(*ylim)
            ax.grid(alpha=0.3)
        axes[r, 0].set_ylabel(name)
        panels.append((axes[r, 0], axes[r, 1], name, left, right))
    for c, side in enumerate(SIDES):
        axes[0, c].set_title(side)
        axes[-1, c].set_xlabel("step")
    if title:
        fig.suptitle(title)
    return fig, panels


def query_figure(
    query: TrajectoryPreferenceQuery,
    observation_names: Sequence[str],
    title: str = "",
    width: float = 8.0,
) -> Figure:
    """The frame strip of ``query``: ξ_i (left) and ξ_j (right) side by side.

    Args:
        query: the TPQ; both trajectories start from ``query.start``.
        observation_names: one name per observed state variable (the core's
            ``observation_names``).
        title: the figure's title (e.g. the query number).
        width: figure width in inches; the height grows with the number of rows.

    Returns:
        A Matplotlib ``Figure`` (not registered with pyplot): rows of states, then actions.
    """
    fig, panels = _panels(query, observation_names, title, width)
    for ax_l, ax_r, name, left, right in panels:
        action = name.startswith("action")
        for ax, values, color in ((ax_l, left, "C0"), (ax_r, right, "C1")):
            steps = np.arange(len(values))
            if action:  # a_t holds from step t to t + 1
                ax.step(
                    np.arange(len(values) + 1),
                    np.append(values, values[-1]),
                    "-",
                    where="post",
                    color=color,
                )
            else:
                ax.plot(steps, values, "o-", color=color, markersize=3)
                ax.plot(0, values[0], "ks", markersize=5)
    return fig


def query_animation(
    query: TrajectoryPreferenceQuery,
    observation_names: Sequence[str],
    title: str = "",
    width: float = 8.0,
    fps: int = 4,
) -> bytes:
    """``query`` as a GIF: the panels of :func:`query_figure` growing one step per frame.

    Frame t shows steps 0..t of both trajectories (K + 1 frames), so a person sees both unfold
    from the common start at the same pace. Returns the GIF's bytes (for
    ``ipywidgets.Image(format="gif")`` or a file).
    """
    fig, panels = _panels(query, observation_names, title, width)
    lines: list[tuple[Line2D, FloatArray]] = []
    for ax_l, ax_r, _, left, right in panels:
        for ax, values, color in ((ax_l, left, "C0"), (ax_r, right, "C1")):
            (line,) = ax.plot([], [], "o-", color=color, markersize=3)
            ax.plot(0, values[0], "ks", markersize=5)
            lines.append((line, values))

    def frame(t: int) -> list[Artist]:
        for line, values in lines:
            n = min(t + 1, len(values))
            line.set_data(np.arange(n), values[:n])
        return [line for line, _ in lines]

    animation = FuncAnimation(fig, frame, frames=query.K + 1, blit=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "query.gif"
        animation.save(str(path), writer=PillowWriter(fps=fps))
        return path.read_bytes()


def trajectory_figure(
    observations: FloatArray,
    observation_names: Sequence[str],
    title: str = "",
    width: float = 8.0,
) -> Figure:
    """One trajectory's observed states ``(T+1) x obs_dim`` against the step, a row each."""
    observations = np.asarray(observations)
    if observations.ndim != 2 or observations.shape[1] != len(observation_names):
        raise ValueError(
            f"observations must be (T+1) x {len(observation_names)} for the names "
            f"{tuple(observation_names)}, got shape {observations.shape}"
        )
    n = len(observation_names)
    fig = Figure(figsize=(width, 0.4 + 0.9 * n), layout="constrained")
    axes = np.atleast_1d(fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0])
    steps = np.arange(len(observations))
    for ax, name, values in zip(axes, observation_names, observations.T, strict=True):
        ax.plot(steps, values, color="C2")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("step")
    if title:
        fig.suptitle(title)
    return fig


def figure_png(fig: Figure, dpi: int = 80) -> bytes:
    """``fig`` rendered to PNG bytes by the Agg canvas."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()
