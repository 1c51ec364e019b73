"""The paper's Figs. 2–4 layout (`hil paper`), and one logged run's figure (`hil replay`).

Paper: left column the whole run, right column a zoom on the transient (Figs. 2, 3)
or the adaptation states ``φ_c`` (Fig. 4), one colour per controller. Replay: the same
signals of one run with its events, timing and outcome (:func:`figure_run`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .errors import LogError
from .trajectory import Trajectory

COLOURS = {"spsdc-ga": "tab:blue", "l00": "tab:orange", "sk97": "tab:green"}


def plot_paper(
    trajs: Mapping[str, Trajectory], out: Path, zoom_s: float = 2.0, title: str = ""
) -> None:
    """One colour per controller; a variant of a controller (label ≠ its name) dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(trajs.values()))
    n = first.q.shape[1]
    p = first.theta_hat.shape[1]
    rows = 2 * n + p
    fig, axes = plt.subplots(
        rows, 2, figsize=(12, 2.1 * rows), gridspec_kw={"width_ratios": [3, 1]}, squeeze=False
    )
    for name, tr in trajs.items():
        style = {
            "color": COLOURS.get(tr.controller),
            "linestyle": "-" if name == tr.controller else "--",
            "label": name,
        }
        zoom = tr.t <= zoom_s
        err = tr.q_err
        for i in range(n):
            for ax, sel in ((axes[i, 0], slice(None)), (axes[i, 1], zoom)):
                ax.plot(tr.t[sel], [math.degrees(v) for v in err[sel, i]], **style)
            for ax, sel in ((axes[n + i, 0], slice(None)), (axes[n + i, 1], zoom)):
                ax.plot(tr.t[sel], tr.u[sel, i], **style)
        for j in range(p):
            axes[2 * n + j, 0].plot(tr.t, tr.theta_hat[:, j], **style)
            axes[2 * n + j, 1].plot(tr.t, tr.phi_c[:, j], **style)
    for i in range(n):
        axes[i, 0].set_ylabel(f"q̄{i + 1} [deg]")
        axes[n + i, 0].set_ylabel(f"u{i + 1} [N m]")
        bound = first.torque_bounds[i]
        for ax in axes[n + i]:
            for s in (1, -1):
                ax.axhline(s * bound, color="red", linestyle="--", linewidth=0.8)
    for j in range(p):
        axes[2 * n + j, 0].set_ylabel(f"θ̂{j + 1} [N m]")
        axes[2 * n + j, 1].set_ylabel(f"φc{j + 1}")
    axes[0, 0].set_title(
        "Fig. 2: position errors / Fig. 3: control signals / Fig. 4: estimates"
        + (f" — {title}" if title else "")
    )
    axes[0, 1].set_title(f"zoom 0–{zoom_s:g} s; φc")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    for ax in axes.flat:
        ax.grid(True, linewidth=0.3)
    axes[0, 0].legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    save(fig, out)


def save(fig: Any, out: Path) -> None:
    """Write ``fig`` to ``out`` (LogError naming the file on failure) and release it."""
    import matplotlib.pyplot as plt

    try:
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise LogError(f"{out}: cannot write the plot: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


#: Event levels marked on a replay plot's time axis, and their colours (info: only `stop`).
EVENT_COLOURS = {"fault": "red", "error": "red", "warning": "darkorange", "info": "grey"}


def outcome(events: Sequence[Mapping[str, Any]]) -> str:
    """A run's outcome in a few words, from its events: the first fault latched, or ok."""
    for e in events:
        if str(e.get("code", "")).startswith("fault_"):
            return f"FAULT {str(e['code'])[6:].upper()} at t = {float(e['t']):.3f} s"
    return "ok, no fault"


def figure_run(
    tr: Trajectory,
    events: Sequence[Mapping[str, Any]] = (),
    timing: Sequence[Mapping[str, Any]] = (),
    title: str = "",
    zoom_s: float = 2.0,
) -> Any:
    """`hil replay --plot`'s figure of one logged run (the caller saves or inspects it).

    Rows: each joint's position error, each control signal against ``±T_i``, each θ̂ and
    φ_c, and the cycle timing (lateness of the wake-up, compute time). Events other than
    ``info`` ones (but the ``stop``) are vertical lines on every row, named in the top
    row's legend.
    A right-hand zoom on the first ``zoom_s`` s only when the run is longer than that. The
    y-range of ``u`` is the data's: ``±T_i`` is drawn where it falls in it and named in
    the panel otherwise, so a bound far above ``u`` does not flatten it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, p = tr.q.shape[1], tr.theta_hat.shape[1]
    zoom = bool(len(tr.t)) and float(tr.t[-1]) > zoom_s
    rows = 2 * n + 2 * p + 1
    fig, axes = plt.subplots(
        rows, 2 if zoom else 1, figsize=(12 if zoom else 9, 1.9 * rows), squeeze=False,
        gridspec_kw={"width_ratios": [3, 1]} if zoom else None, sharex="col",
    )  # fmt: skip
    near = tr.t <= zoom_s
    t_timing = [float(m["t"]) for m in timing]
    series: list[tuple[str, Any, Any]] = []
    err = tr.q_err
    series += [(f"q̄{i + 1} [deg]", tr.t, [math.degrees(v) for v in err[:, i]]) for i in range(n)]
    series += [(f"u{i + 1} [N m]", tr.t, tr.u[:, i]) for i in range(n)]
    series += [(f"θ̂{j + 1}", tr.t, tr.theta_hat[:, j]) for j in range(p)]
    series += [(f"φc{j + 1}", tr.t, tr.phi_c[:, j]) for j in range(p)]
    colour = COLOURS.get(tr.controller, "tab:blue")
    for r, (label, t, y) in enumerate(series):
        axes[r, 0].plot(t, y, color=colour)
        axes[r, 0].set_ylabel(label)
        if zoom:
            axes[r, 1].plot(t[near], list(y[k] for k in range(len(t)) if near[k]), color=colour)
    for i in range(n):
        for ax in axes[n + i]:
            _bounds(ax, float(tr.torque_bounds[i]))
    tax = axes[-1]
    for ax, sel in ((tax[0], None), *(((tax[1], zoom_s),) if zoom else ())):
        keep = [k for k, t in enumerate(t_timing) if sel is None or t <= sel]
        for key, style in (("lateness_us", "-"), ("compute_us", ":")):
            ax.plot([t_timing[k] for k in keep], [timing[k][key] for k in keep], style,
                    color="black", linewidth=0.8, label=key.removesuffix("_us"))  # fmt: skip
    tax[0].set_ylabel("timing [us]")
    tax[0].legend(loc="upper right", fontsize="small")
    marked = [e for e in events if e.get("level") != "info" or e.get("code") == "stop"]
    for e in marked:
        c = EVENT_COLOURS.get(str(e.get("level")), "grey")
        t = float(e["t"])
        for ax in axes[:, 0] if not zoom or t > zoom_s else axes.flat:
            name = f"{t:.3f} s {e['code']}" if ax is axes[0, 0] else "_nolegend_"
            ax.axvline(t, color=c, linewidth=0.9, linestyle="--", label=name)
    if marked:
        axes[0, 0].legend(loc="lower right", fontsize="x-small", title="events",
                          title_fontsize="x-small")  # fmt: skip
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    for ax in axes.flat:
        ax.grid(True, linewidth=0.3)
    if zoom:
        axes[0, 1].set_title(f"zoom 0–{zoom_s:g} s", fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _bounds(ax: Any, bound: float) -> None:
    """``±bound`` on a control-signal panel: lines where the data's range reaches them,
    else named in the corner; the y-range stays the data's (plus a margin)."""
    lo, hi = ax.get_ylim()
    inside = [s * bound for s in (1, -1) if lo <= s * bound <= hi]
    for b in inside:
        ax.axhline(b, color="red", linestyle="--", linewidth=0.8)
    if len(inside) < 2:
        ax.text(0.995, 0.04, f"±T = ±{bound:g} N m" + (" (off scale)" if not inside else ""),
                transform=ax.transAxes, ha="right", va="bottom", fontsize="x-small",
                color="red")  # fmt: skip
    ax.set_ylim(lo, hi)


def plot_run(
    tr: Trajectory,
    out: Path,
    events: Sequence[Mapping[str, Any]] = (),
    timing: Sequence[Mapping[str, Any]] = (),
    title: str = "",
) -> None:
    save(figure_run(tr, events, timing, title), out)
