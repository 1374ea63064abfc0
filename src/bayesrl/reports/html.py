"""A self-contained HTML diagnostics report of a results directory.

``write_report(DIR)`` writes ``DIR/report.html`` with every image embedded: the learning
curves, the summary table and headline metrics, and for each stored posterior the ArviZ
summary (R-hat, bulk and tail ESS, MCSE), the divergence count and trace and rank plots.
Values failing the usual thresholds — R-hat > 1.01, bulk ESS < 400, any divergence — are
listed in a warning box at the top and highlighted where they occur.
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import arviz as az
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from bayesrl.errors import ConfigError, DamagedFileError
from bayesrl.inference.role_prior import (
    coassignment_matrix,
    partition_changes,
    partition_mode,
)
from bayesrl.utils import atomic_write, read_json

RHAT_MAX = 1.01
ESS_BULK_MIN = 400
MAX_PLOTTED_VARIABLES = 6

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; }
table { border-collapse: collapse; font-size: .9em; margin: .5em 0 1.5em; }
th, td { border: 1px solid #ddd; padding: .25em .6em; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
.flags { background: #fff3f0; border: 2px solid #d33; padding: .6em 1.2em; margin: 1em 0; }
.ok { background: #f0fff3; border: 2px solid #3a3; padding: .6em 1.2em; margin: 1em 0; }
.bad { background: #ffd6d0; font-weight: bold; }
img { max-width: 100%; } code { background: #f5f5f5; padding: 0 .2em; }
"""


def _png(fig: Any) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buffer.getvalue()).decode()


def _img(data: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


@contextlib.contextmanager
def _single_chain_quiet(idata: az.InferenceData) -> Iterator[None]:
    """With one chain ArviZ logs a shape warning for every variable it summarises or plots;
    the report states it once instead (:func:`posterior_diagnostics`)."""
    arviz_log = az._log  # ArviZ's own Logger instance, not registered with logging
    level = arviz_log.level
    if int(idata["posterior"].sizes.get("chain", 1)) < 2:
        arviz_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        arviz_log.setLevel(level)


def posterior_diagnostics(idata: az.InferenceData) -> tuple[pd.DataFrame, int, list[str]]:
    """ArviZ summary, divergence count and the list of threshold failures of one posterior."""
    # A variable that never moves (a frozen role, a constant deterministic) has no defined
    # ESS or R-hat: ArviZ returns NaN for it after a 0/0, which is the answer, not an error.
    chains = int(idata["posterior"].sizes.get("chain", 1))
    with _single_chain_quiet(idata), np.errstate(invalid="ignore", divide="ignore"):
        summary = az.summary(idata, kind="all")
    divergences = 0
    if hasattr(idata, "sample_stats") and "diverging" in idata.sample_stats:
        divergences = int(idata.sample_stats["diverging"].values.sum())
    failures = [
        f"{name}: r_hat = {row['r_hat']:.3f} > {RHAT_MAX}"
        for name, row in summary.iterrows()
        if row["r_hat"] > RHAT_MAX
    ]
    failures += [
        f"{name}: ess_bulk = {row['ess_bulk']:.0f} < {ESS_BULK_MIN}"
        for name, row in summary.iterrows()
        if row["ess_bulk"] < ESS_BULK_MIN
    ]
    if chains < 2:
        failures.append("one chain: R-hat is undefined (run 2 or more chains)")
    if divergences:
        failures.append(f"{divergences} divergent transitions")
    return summary, divergences, failures


def _summary_html(summary: pd.DataFrame) -> str:
    table = summary.round(3)
    rows = []
    header = "".join(f"<th>{html.escape(str(c))}</th>" for c in ["", *table.columns])
    for name, row in table.iterrows():
        cells = [f"<td>{html.escape(str(name))}</td>"]
        for column, value in row.items():
            bad = (column == "r_hat" and value > RHAT_MAX) or (
                column == "ess_bulk" and value < ESS_BULK_MIN
            )
            cells.append(f'<td class="{"bad" if bad else ""}">{value}</td>')
        rows.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{header}</tr>{''.join(rows)}</table>"


#: Headline keys that repeat the table's final mean (same number, another name).
_FINAL_VALUE_KEYS = frozenset({"curve_last", "final_value_mean"})


def _results_table(summary: dict[str, Any]) -> str:
    """Per algorithm: runs, the final curve point's mean and IQM with the IQM's one 95%
    interval, then the headline metrics (those repeating the final mean left out)."""
    headline = summary.get("headline", {})
    metric_names: list[str] = sorted(
        {
            k
            for alg in summary["algorithms"]
            for k in headline.get(alg, {})
            if isinstance(headline.get(alg), dict) and k not in _FINAL_VALUE_KEYS
        }
    )
    head = ["algorithm", "runs", "final mean", "final IQM", "95% interval (IQM)", *metric_names]
    rows = []
    for alg, stats in summary["algorithms"].items():
        last = stats["curve"][-1] if stats["curve"] else None
        values = [
            alg,
            str(len(stats["runs"])),
            "" if last is None else f"{last['mean']:.2f}",
            "" if last is None or "iqm" not in last else f"{last['iqm']:.2f}",
            "" if last is None else f"[{last['ci95_low']:.2f}, {last['ci95_high']:.2f}]",
        ]
        for m in metric_names:
            v = headline.get(alg, {}).get(m)
            values.append("—" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)))
        rows.append("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in values) + "</tr>")
    header = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    return f"<table><tr>{header}</tr>{''.join(rows)}</table>"


def _interval_note(summary: dict[str, Any]) -> str:
    """What the table's interval is, as the summary records it."""
    methods = {stats.get("interval") for stats in summary["algorithms"].values()} - {None}
    if not methods:
        return ""
    return f"<p>interval: {html.escape('; '.join(sorted(methods)))}, across runs.</p>"


def _partition_html(idata: az.InferenceData) -> str:
    """The role partition posterior of a ch. 4 fit: co-assignment heatmap, posterior mode,
    and how often the chain changed partition (labels are exchangeable, so the role
    parameters' R-hat says little; these summaries do not depend on the labels)."""
    co = coassignment_matrix(idata)
    mode, frequency = partition_mode(idata)
    changes, distinct = partition_changes(idata)
    posterior = idata["posterior"]
    units = [str(u) for u in posterior["assignment"].coords["unit"].values]
    fig, ax = plt.subplots(figsize=(1.2 + 0.45 * len(units), 1 + 0.45 * len(units)))
    image = ax.imshow(co, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(len(units)), units, rotation=90)
    ax.set_yticks(range(len(units)), units)
    ax.set_title("P(same role)")
    fig.colorbar(image, ax=ax, fraction=0.046)
    groups: dict[int, list[str]] = {}
    for unit, label in zip(units, mode, strict=True):
        groups.setdefault(label, []).append(unit)
    mode_text = " | ".join(" ".join(g) for g in groups.values())
    draws = posterior.sizes.get("chain", 1) * posterior.sizes.get("draw", 0)
    return (
        f"<p>role partition: posterior mode <code>{html.escape(mode_text)}</code> in "
        f"{frequency:.0%} of {draws} draws; the chain changed partition {changes} times and "
        f"visited {distinct} distinct partitions.</p>" + _img(_png(fig), "co-assignment matrix")
    )


def write_report(root: Path | str) -> Path:
    """Write ``root/report.html`` for a results directory and return its path.

    Raises:
        ConfigError: ``root`` is not a results directory with a ``summary.json``.
    """
    root = Path(root)
    summary_path = root / "summary.json"
    if not summary_path.exists():
        raise ConfigError(
            f"{root} holds no summary.json; run an experiment with --out {root} first"
        )
    summary = read_json(summary_path, DamagedFileError, decode=True)

    sections: list[str] = []
    all_failures: list[str] = []
    posterior_paths = (
        sorted((root / "posteriors").glob("*.nc")) if (root / "posteriors").exists() else []
    )
    for path in posterior_paths:
        try:
            idata = az.from_netcdf(path)
        except (OSError, ValueError, KeyError) as err:
            raise DamagedFileError(f"{path} is damaged: {err}") from None
        table, divergences, failures = posterior_diagnostics(idata)
        all_failures += [f"{path.stem} — {f}" for f in failures]
        names = list(idata.posterior.data_vars)[:MAX_PLOTTED_VARIABLES]
        with warnings.catch_warnings(), _single_chain_quiet(idata):
            # a constant variable has no density to draw
            warnings.filterwarnings("ignore", message=".*single value or no finite values")
            trace = az.plot_trace(idata, var_names=names, compact=True)
        panels = sum(
            int(
                np.prod(
                    [n for d, n in idata.posterior[v].sizes.items() if d not in ("chain", "draw")]
                )
            )
            for v in names
        )
        shown = min(panels, int(az.rcParams["plot.max_subplots"]))
        with warnings.catch_warnings(), _single_chain_quiet(idata):
            # ArviZ warns when it caps the panels; the report says so below
            warnings.filterwarnings("ignore", message=r".*plot\.max_subplots", category=UserWarning)
            rank = az.plot_rank(idata, var_names=names)
        capped = (
            f"<p>rank plot: the first {shown} of {panels} panels (ArviZ's "
            "<code>plot.max_subplots</code>).</p>"
            if shown < panels
            else ""
        )
        partitions = _partition_html(idata) if "assignment" in idata.posterior else ""
        sections.append(
            f"<h3>{html.escape(path.stem)}</h3>"
            f"<p>chains × draws: {idata.posterior.sizes.get('chain', 1)} × "
            f"{idata.posterior.sizes.get('draw', 0)}; divergences: "
            f'<span class="{"bad" if divergences else ""}">{divergences}</span></p>'
            + _summary_html(table)
            + _img(_png(np.ravel(trace)[0].figure), f"trace plot {path.stem}")
            + _img(_png(np.ravel(rank)[0].figure), f"rank plot {path.stem}")
            + capped
            + partitions
        )

    if all_failures:
        flags = (
            f'<div class="flags"><strong>{len(all_failures)} diagnostic(s) fail the '
            "thresholds</strong>"
            f" (R-hat &gt; {RHAT_MAX}, bulk ESS &lt; {ESS_BULK_MIN}, any divergence):<ul>"
            + "".join(f"<li>{html.escape(f)}</li>" for f in all_failures)
            + "</ul></div>"
        )
    elif posterior_paths:
        flags = (
            f'<div class="ok">All {len(posterior_paths)} posterior(s) pass the R-hat, ESS '
            "and divergence checks.</div>"
        )
    else:
        flags = (
            '<div class="ok">This experiment stores no posteriors; no MCMC diagnostics apply.</div>'
        )

    curves = root / "curves.png"
    curves_html = ""
    if curves.exists():
        image = curves.read_bytes()
        if not image.startswith(b"\x89PNG\r\n\x1a\n"):
            raise DamagedFileError(
                f"{curves} is damaged ({len(image)} bytes, not a PNG image); "
                f"`bayesrl summarise {root}` rebuilds it"
            )
        curves_html = _img(base64.b64encode(image).decode(), "learning curves")
    config = html.escape(json.dumps(summary["config"], indent=1))
    body = (
        f"<h1>bayesrl report: {html.escape(summary['experiment'])}</h1>"
        + flags
        + f"<h2>Learning curves</h2>{curves_html}"
        + f"<p><strong>value</strong>: {html.escape(summary.get('value_definition', ''))}</p>"
        + "<h2>Summary</h2>"
        + _results_table(summary)
        + _interval_note(summary)
        + "<h2>Posteriors</h2>"
        + ("".join(sections) if sections else "<p>None stored.</p>")
        + "<h2>Run</h2>"
        + f"<p>seed {summary['seed']}, commit "
        + f"<code>{html.escape(str(summary.get('git_commit')))}</code>, "
        + f"Python {html.escape(str(summary.get('python')))}</p>"
        + f"<details><summary>config</summary><pre>{config}</pre></details>"
        + "<details><summary>package versions</summary><pre>"
        + html.escape(json.dumps(summary.get("versions", {}), indent=1))
        + "</pre></details>"
    )
    page = (
        "<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>bayesrl report: {html.escape(summary['experiment'])}</title>"
        f"<style>{STYLE}</style></head><body>{body}</body></html>"
    )
    out = root / "report.html"
    atomic_write(out, page.encode("utf-8"))
    return out
