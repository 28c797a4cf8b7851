"""Plots of ``flightsw endurance --plot DIR`` (matplotlib, Agg; the only endurance module that writes files).

soc.png: state of charge over the days, nominal, with the OUQ band (the trajectories of the extremal
scenario's support points, and of the box's best and worst corners); power.png: P_g and P_c over time.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np


def write_plots(out_dir, spec, result, cert) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightsw.endurance.model import energy_trajectory

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    h = result.t_end_s / 3600.0
    sc = cert.result.upper_scenario
    names = list(sc.points)
    combos = list(itertools.product(*[sc.points[n] for n in names]))
    fig, ax = plt.subplots(figsize=(9, 4.5))
    trajs = []
    for combo in combos:
        kw = dict(zip(names, combo))
        e, cap, _, _ = energy_trajectory(spec, **kw)
        trajs.append(e.reshape(-1) / float(np.asarray(cap).reshape(-1)[0]))
    if trajs:
        arr = np.array(trajs)
        ax.fill_between(h, arr.min(axis=0), arr.max(axis=0), color="tab:orange", alpha=0.3,
                        label="OUQ band (extremal scenario's support)")
    ax.plot(h, result.soc, color="tab:blue", label="nominal")
    ax.axhline(spec.reserve_soc, color="tab:red", ls="--", label="reserve")
    ax.set_xlabel("time from start [h]")
    ax.set_ylabel("state of charge [-]")
    ax.set_title(f"U = sup P[min SoC < reserve] = {cert.result.upper_bound:.4f}")
    ax.legend(loc="best")
    p1 = d / "soc.png"
    fig.savefig(p1, dpi=110, bbox_inches="tight")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    hm = result.t_mid_s / 3600.0
    ax.plot(hm, result.pg_w, label="P_g (PV to bus)")
    ax.plot(hm, result.pc_w, label="P_c (consumption)")
    ax.set_xlabel("time from start [h]")
    ax.set_ylabel("power [W]")
    ax.legend(loc="best")
    p2 = d / "power.png"
    fig.savefig(p2, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return [str(p1), str(p2)]
