"""A fleet run's ``report.png``: the formation seen from above (the leader's and every
follower's track, in I: north up, east right, m), each follower's position and
orientation errors against its own desired view (vtrack.ladder.summary.error_series), and
the distance between every pair of followers with the scenario's ``min_separation_m``."""

from __future__ import annotations

import numpy as np

__all__ = ["draw_fleet_report", "pair_distances"]


def _truth(mcap_path):
    from vtrack.logs.reader import load
    return [o for _t, o in load(mcap_path, ["/truth"]).get("/truth", [])]


def pair_distances(truths: dict):
    """{(a, b): (t, d)}: distance (m) between followers a < b at the truth times they
    share (the samples are at the same simulated instants in lockstep)."""
    pos = {s: {round(float(d["t"]), 6): np.asarray(d["x_IF_I"], float) for d in tr}
           for s, tr in truths.items()}
    ids = sorted(pos)
    out = {}
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            ts = sorted(set(pos[a]) & set(pos[b]))
            out[(a, b)] = (np.array(ts), np.array([np.linalg.norm(pos[a][t] - pos[b][t])
                                                    for t in ts]))
    return out


def draw_fleet_report(flights: dict, png_path, title: str = "", summary: dict | None = None):
    """``flights``: {sysid: (scenario, flight.mcap path)}.  Writes ``png_path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtrack.ladder.summary import error_series

    truths = {s: _truth(p) for s, (_sc, p) in flights.items() if p.is_file()}
    truths = {s: t for s, t in truths.items() if t}
    fig, ax = plt.subplots(2, 2, figsize=(13, 10))
    top, pe, oe, sep = ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1]
    leader_drawn = False
    for s, tr in truths.items():
        x = np.array([d["x_IF_I"] for d in tr], dtype=float)
        (ln,) = top.plot(x[:, 1], x[:, 0], lw=1.0, label=f"vehicle {s}")
        top.plot(x[0, 1], x[0, 0], "o", color=ln.get_color(), ms=4)
        if not leader_drawn and "x_IL_I" in tr[0]:
            xl = np.array([d["x_IL_I"] for d in tr], dtype=float)
            top.plot(xl[:, 1], xl[:, 0], "k--", lw=1.0, label="leader")
            leader_drawn = True
        sc = flights[s][0]
        t, p, o = error_series(tr, sc)
        pe.plot(t, p, lw=1.0, color=ln.get_color(), label=f"vehicle {s}")
        oe.plot(t, o, lw=1.0, color=ln.get_color(), label=f"vehicle {s}")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("east y (m)")
    top.set_ylabel("north x (m)")
    top.set_title("formation from above (o: start)")
    top.legend(fontsize=8)
    pe.set_title("position error ‖x_CL − x_CL*‖ (m)")
    pe.set_xlabel("t (s)")
    pe.set_yscale("log")
    pe.legend(fontsize=8)
    oe.set_title("orientation error ‖log R_L^C (R_L*^C)ᵀ‖ (rad)")
    oe.set_xlabel("t (s)")
    oe.set_yscale("log")
    for (a, b), (t, d) in pair_distances(truths).items():
        sep.plot(t, d, lw=1.0, label=f"{a}–{b}")
    ms = (summary or {}).get("separation", {}).get("min_separation_m")
    if ms:
        sep.axhline(ms, color="r", ls=":", label=f"min_separation_m {ms:g}")
    sep.set_title("distance between followers (m)")
    sep.set_xlabel("t (s)")
    sep.legend(fontsize=8)
    if summary:
        w = summary.get("fleet", {}).get("worst", {})
        if w.get("position_error_rms_m") is not None:
            title += (f"\nworst position RMS {w['position_error_rms_m']:.3f} m (vehicle "
                      f"{w['position_error_rms_sysid']}), worst orientation RMS "
                      f"{w['orientation_error_rms_rad']:.4f} rad")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
