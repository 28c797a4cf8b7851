"""PNG plots of a replay timeline (matplotlib, Agg backend; no display needed).

One figure each: P_c; P_g and I_PV with their uncertainty bands; P_non with
the OUQ bound; battery state; the decisions on the time axis.  Every figure
marks the acting decisions with vertical lines so they line up across plots.

Values that are not finite or beyond ``PLOT_LIMIT`` in magnitude are masked
(NaN, a gap in the line): one absurd row must not take the axes (or
matplotlib's tick arithmetic) with it.  A figure that still fails is skipped
and named in the summary's notes; the other figures are written.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

_ACTION_COLORS = {"RETUNE_GAINS": "tab:orange", "LIMIT_SPEED": "tab:red", "RESTORE": "tab:green"}
#: larger magnitudes are masked in the plots (no plotted quantity is near it: W, A, V, s, -)
PLOT_LIMIT = 1e12


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _arr(c: Mapping[str, list], key: str):
    """Column ``key`` as floats, with None, non-finite and absurd (> PLOT_LIMIT) values masked to NaN."""
    import numpy as np

    a = np.array([np.nan if x is None else x for x in c[key]], dtype=float)
    with np.errstate(invalid="ignore"):
        a[~(np.abs(a) <= PLOT_LIMIT)] = np.nan
    return a


def _mark_decisions(ax, decisions: Sequence[Mapping[str, Any]], t0: float, legend: bool = False) -> None:
    import math

    seen = set()
    for d in decisions:
        if not isinstance(d.get("t_s"), (int, float)) or not math.isfinite(d["t_s"] - t0):
            continue
        a = d["action"]
        label = a if (legend and a not in seen) else None
        seen.add(a)
        ax.axvline(d["t_s"] - t0, color=_ACTION_COLORS.get(a, "tab:purple"), lw=0.8, alpha=0.6, ls="--", label=label)


def _arr_inf(c: Mapping[str, list], key: str):
    """Column ``key`` as floats keeping +-inf (P_non of a vehicle generating nothing), None as NaN."""
    import numpy as np

    return np.array([np.nan if x is None else x for x in c[key]], dtype=float)


def _finish_pair(fig, a1, a2, ylabel2: str, xlabel: str, dec, t0: float, title: str):
    """The lower axis labelled with its legend, decisions marked on both, the title on top."""
    a2.set_ylabel(ylabel2)
    a2.set_xlabel(xlabel)
    a2.legend(loc="upper right", fontsize=7)
    for a in (a1, a2):
        _mark_decisions(a, dec, t0)
    a1.set_title(title)
    return fig


def _band(ax, t, y, s, color, label):
    import numpy as np

    ax.plot(t, y, color=color, lw=1.0, label=label)
    ok = np.isfinite(y) & np.isfinite(s)
    if ok.any():
        ax.fill_between(t, y - s, y + s, where=ok, color=color, alpha=0.25, lw=0, label=f"{label} +- 1 sigma")


def write_plots(res, out: Path) -> dict[str, Path]:
    """Write the PNGs for ReplayResult ``res`` into ``out``; returns name -> path.

    Never raises for what the data hold: a figure that fails is skipped and
    named in ``res.summary["notes"]``.
    """
    import numpy as np

    plt = _plt()
    c = res.columns
    t_abs = _arr(c, "t_s")
    fin_t = t_abs[np.isfinite(t_abs)]
    files: dict[str, Path] = {}
    if fin_t.size == 0:
        res.summary.setdefault("notes", []).append("no plots: no finite log time")
        return files
    t0 = float(fin_t[0])
    t = t_abs - t0
    xlabel = f"time since the start of the log [s] (log clock - {t0:.1f} s)"
    dec = res.decisions
    title = Path(res.path).name
    has_pv = bool((res.summary.get("vehicle") or {}).get("has_pv", True))

    def save(fig, name):
        p = out / name
        # fixed margins in inches: tight_layout measured every text element (40 % of the plotting time)
        h = fig.get_figheight()
        fig.subplots_adjust(left=0.08, right=0.98, top=1.0 - 0.32 / h, bottom=0.55 / h, hspace=0.35)
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files[name] = p

    for name, draw in (("pc.png", _fig_pc), ("pg_ipv.png", _fig_pg), ("pnon_ouq.png", _fig_pnon),
                       ("battery.png", _fig_battery), ("decisions.png", _fig_decisions)):
        try:
            fig = draw(plt, c, t, t0, dec, xlabel, title, **({"has_pv": has_pv} if draw is _fig_pnon else {}))
            save(fig, name)
        except Exception as exc:  # a figure must never cost the summary or the other figures
            plt.close("all")
            res.summary.setdefault("notes", []).append(f"plot {name} not drawn: {type(exc).__name__}: {exc}")
    return files


def _fig_pc(plt, c, t, t0, dec, xlabel, title):
    import numpy as np

    fig, ax = plt.subplots(figsize=(10, 3.2))
    _band(ax, t, _arr(c, "pc_w"), _arr(c, "pc_std_w"), "tab:blue", "P_c estimate")
    bp = _arr(c, "battery_power_w")
    if np.isfinite(bp).any():
        ax.plot(t, bp, color="0.4", lw=0.6, alpha=0.7, label="battery V I (measured)")
    _mark_decisions(ax, dec, t0, legend=True)
    ax.set_ylabel("power [W]")
    ax.set_xlabel(xlabel)
    ax.set_title(f"{title}: consumed power P_c")
    ax.legend(loc="upper right", fontsize=7)
    return fig


def _fig_pg(plt, c, t, t0, dec, xlabel, title):
    import numpy as np

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    _band(a1, t, _arr(c, "pg_w"), _arr(c, "pg_std_w"), "tab:orange", "P_g estimate")
    lo, hi = _arr(c, "pg_lo_w"), _arr(c, "pg_hi_w")
    if np.isfinite(lo).any():
        a1.plot(t, lo, color="tab:orange", lw=0.5, ls=":", label="P_g bounds (OUQ support)")
        a1.plot(t, hi, color="tab:orange", lw=0.5, ls=":")
    a1.set_ylabel("P_g [W]")
    a1.legend(loc="upper right", fontsize=7)
    _band(a2, t, _arr(c, "ipv_a"), _arr(c, "ipv_std_a"), "tab:olive", "I_PV estimate")
    meas = _arr(c, "pv_current_a")
    if np.isfinite(meas).any():
        a2.plot(t, meas, ".", ms=1.5, color="k", label="PV current (measured)")
    else:
        a2.text(0.01, 0.9, "no PV channel in this log: I_PV is the model's", transform=a2.transAxes, fontsize=8)
    return _finish_pair(fig, a1, a2, "I_PV [A]", xlabel, dec, t0, f"{title}: generated power and PV current")


def _fig_pnon(plt, c, t, t0, dec, xlabel, title, has_pv=True):
    """P_non on a log axis (0.01 to 1000: 0.1 and 50 both read; infinite at the top), and below it the
    OUQ bounds as a band from L to U with epsilon."""
    import numpy as np

    lo_p, hi_p = 0.01, 1000.0
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 5.2), sharex=True)
    pn = _arr_inf(c, "pnon")
    shown = np.where(~np.isnan(pn) & (pn > 0), np.clip(pn, lo_p, hi_p), np.nan)
    a1.set_yscale("log")
    a1.set_ylim(lo_p, hi_p)
    a1.axhline(1.0, color="tab:red", lw=0.8, label="P_non = 1 (break-even)")
    if has_pv and np.isfinite(shown).any():
        a1.plot(t, shown, color="tab:blue", lw=1.0, label="P_non = P_c / P_g (estimated, clipped to the axis)")
    else:
        a1.text(0.01, 0.08, "no PV on this vehicle: P_g = 0, P_non is infinite throughout" if not has_pv
                else "P_non not estimated on this log", transform=a1.transAxes, fontsize=9, color="darkred")
    a1.set_ylabel("P_non [-] (log)")
    a1.legend(loc="upper right", fontsize=7)
    ub, lb = _arr(c, "upper_bound"), _arr(c, "lower_bound")
    if has_pv and np.isfinite(ub).any():
        a2.fill_between(t, np.where(np.isfinite(lb), lb, 0.0), ub, where=np.isfinite(ub), color="tab:purple",
                        alpha=0.3, lw=0, label="[L, U] band")
        a2.plot(t, ub, color="tab:purple", lw=1.0, label="OUQ upper bound U")
        a2.plot(t, lb, color="tab:purple", lw=0.7, ls="--", label="OUQ lower bound L")
    elif not has_pv:
        a2.text(0.01, 0.5, "no PV on this vehicle: never self-powered, U = L = 1 by definition",
                transform=a2.transAxes, fontsize=9, color="darkred")
    eps = _arr(c, "epsilon")
    if np.isfinite(eps).any():
        a2.plot(t, eps, color="tab:red", lw=0.8, ls=":", label="epsilon")
    a2.set_ylim(-0.02, 1.02)
    return _finish_pair(fig, a1, a2, "P[P_non > 1] [-]", xlabel, dec, t0,
                        f"{title}: self-power ratio P_non and its OUQ bounds (estimated)")


def _fig_battery(plt, c, t, t0, dec, xlabel, title):
    import numpy as np

    fig, axs = plt.subplots(3, 1, figsize=(10, 5.5), sharex=True)
    for ax, key, lab in zip(axs, ("battery_voltage_v", "battery_current_a", "battery_remaining_frac"),
                            ("voltage [V]", "current [A]", "remaining [-]")):
        y = _arr(c, key)
        if np.isfinite(y).any():
            ax.plot(t, y, lw=0.9)
        else:
            ax.text(0.01, 0.5, f"{key}: not in this log", transform=ax.transAxes, fontsize=8)
        ax.set_ylabel(lab)
        _mark_decisions(ax, dec, t0)
    axs[-1].set_xlabel(xlabel)
    axs[0].set_title(f"{title}: battery")
    return fig


def _fig_decisions(plt, c, t, t0, dec, xlabel, title):
    import numpy as np

    fig, ax = plt.subplots(figsize=(10, 2.2))
    levels = {"NONE": 0, "RETUNE_GAINS": 1, "LIMIT_SPEED": 2, "RESTORE": 3}
    acts = c["action"]
    y = np.asarray([levels.get(a, 4) for a in acts], dtype=float)
    ax.step(t, y, where="post", color="0.5", lw=0.8)
    for d in dec:
        x = d["t_s"] - t0
        if np.isfinite(x):
            ax.plot(x, levels.get(d["action"], 4), "v", color=_ACTION_COLORS.get(d["action"], "tab:purple"), ms=6)
    ax.set_yticks(list(levels.values()), list(levels.keys()))
    ax.set_ylim(-0.5, 3.5)
    fin = t[np.isfinite(t)]
    lo, hi = float(fin[0]), float(fin[-1])
    ax.set_xlim(lo, hi if hi > lo else lo + 1.0)
    ax.set_xlabel(xlabel)
    ax.set_title(f"{title}: policy decisions ({len(dec)} acting)")
    return fig
