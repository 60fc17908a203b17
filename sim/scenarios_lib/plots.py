"""Figures of the scenarios: one PNG per :class:`PlotSpec`, rendered with matplotlib (Agg).

matplotlib is imported inside :func:`write_figures` only, so running a scenario without
``--out`` (and importing this package) does not pay for it.
"""

from __future__ import annotations

from pathlib import Path

from sim.scenarios_lib.types import ScenarioResult

__all__ = ["write_figures", "write_overview"]


def write_figures(result: ScenarioResult, out_dir: Path, suffix: str = "") -> list[Path]:
    """Write ``<name>-<stem><suffix>.png`` under ``out_dir`` for each plot of ``result``;
    returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for spec in result.plots:
        n = len(spec.panels)
        fig, axes = plt.subplots(n, 1, figsize=(8.0, 2.8 * n + 0.6), squeeze=False)
        for ax, panel in zip(axes[:, 0], spec.panels, strict=True):
            for line in panel.lines:
                x, y = result.series[line.x], result.series[line.y]
                marker = line.style in (".", "o-", "s-")
                ax.plot(
                    x,
                    y,
                    line.style,
                    label=line.label,
                    color=line.color,
                    markersize=3 if marker else None,
                    linewidth=1.0,
                )
            ax.set_xlabel(panel.xlabel)
            ax.set_ylabel(panel.ylabel)
            if panel.log_y:
                ax.set_yscale("log")
            if panel.log_x:
                ax.set_xscale("log")
            if panel.equal_aspect:
                ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc="best")
        fig.suptitle(spec.title, fontsize=9)
        fig.tight_layout()
        path = out_dir / f"{result.name}-{spec.stem}{suffix}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def write_overview(result: ScenarioResult, out_dir: Path, suffix: str = "") -> Path:
    """Write ``<name>-overview<suffix>.png``: the visualiser's overview figure (field view and
    plots over time), the same figure ``racbotctl viz --png`` draws of a recording. Drawn from
    ``result.overview`` (the recording of the scenario's nominal run) when the scenario keeps
    one, else from ``result.series``."""
    from racbotd.viz.figures import write_overview_png
    from racbotd.viz.series import from_named_series, from_recording

    title = f"racbot-sim scenario {result.name}, seed {result.seed} (lock-step)"
    if result.overview is not None:
        header = result.overview.header
        run = header.get("title") or header.get("note")
        series = from_recording(result.overview, f"{title}: {run}" if run else title)
    else:
        series = from_named_series(result.series, title)
    return write_overview_png(series, out_dir / f"{result.name}-overview{suffix}.png")
