"""The paper's Figs 2–8 from recorded sessions (matplotlib, Agg).

Each ``fig_N(ctx)`` returns ``(figure, note)``; the figure is None (with the reason in the note) when
the session lacks the topics it needs.  Colours follow the paper: proposed (reactive) blue, minimum
jerk red.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.analysis.metrics import Swing, desired_joint_angles, slope  # noqa: E402
from services.analysis.session import Session, Table  # noqa: E402

COLOR = {"reactive": "tab:blue", "minjerk": "tab:red"}
LABEL = {"reactive": "proposed (reactive)", "minjerk": "minimum jerk"}
STICK = ("hip", "knee", "ankle", "heel", "toe", "ankle")


@dataclass
class Context:
    sessions: list[Session]
    swings: list[Swing]
    cfg: Mapping[str, Any]
    no_lidar: dict[int, Table] = field(default_factory=dict)   # session index → re-estimate without LIDAR
    with_lidar: dict[int, Table] = field(default_factory=dict)  # session index → re-estimate (none recorded)

    def estimate(self, si: int) -> Table:
        s = self.sessions[si]
        return s.estimate if len(s.estimate) else self.with_lidar.get(si, s.estimate)


def _pick_swing(ctx: Context, need: Callable[[Session, Swing], bool]) -> tuple[Session, Swing] | None:
    """The median-duration swing among those that satisfy ``need`` (a typical swing, deterministic)."""
    cands = [(ctx.sessions[w.session], w) for w in ctx.swings if need(ctx.sessions[w.session], w)]
    if not cands:
        return None
    cands.sort(key=lambda sw: (sw[1].duration, sw[1].session, sw[1].index))
    return cands[len(cands) // 2]


# ---------------------------------------------------------------- Fig. 2
def fig2(ctx: Context):
    def usable(s, w):
        return s.has_truth and len(ctx.estimate(w.session).window(w.t0, w.t1)) > 10

    # prefer a swing of a session that was also re-estimated without the LIDAR (only the first
    # analysis.reestimate_max_recordings are), so the figure shows all three
    pick = (_pick_swing(ctx, lambda s, w: usable(s, w) and w.session in ctx.no_lidar)
            or _pick_swing(ctx, usable))
    if pick is None:
        return None, "Fig. 2 needs estimate/leg and truth/leg"
    s, w = pick
    fig, ax = plt.subplots(figsize=(9, 4))
    times = np.linspace(w.t0, w.t1, 7)
    tr = s.truth
    hip0 = tr.xyz("hip")[tr.at(w.t0)][0]
    nl = ctx.no_lidar.get(w.session)
    for k, tq in enumerate(times):
        i = tr.at(tq)
        disp = tr.xyz("hip")[i][0] - hip0 + 0.35 * k   # spread the instants apart, as in the paper
        for tb, color, lab, ls in ((tr, "k", "truth", "-"), (ctx.estimate(w.session), "tab:blue", "EKF", "-"),
                                   (nl, "tab:orange", "EKF without LIDAR", "--")):
            if tb is None or not len(tb):
                continue
            j = tb.at(tq)
            if abs(tb["t"][j] - tq) > 0.01:
                continue
            hx = tb.xyz("hip")[j][0]
            xs = [tb.xyz(p)[j][0] - hx + disp for p in STICK]
            zs = [tb.xyz(p)[j][2] for p in STICK]
            ax.plot(xs, zs, ls, color=color, lw=1.5, marker="o", ms=2.5, label=lab if k == 0 else None)
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x, m (instants spread 0.35 m apart; estimate sticks aligned at the true hip)")
    ax.set_ylabel("z, m")
    ax.set_title(f"Fig. 2: leg pose in swing {w.index} ({w.controller}), EKF vs truth")
    ax.legend(loc="upper right", fontsize=8)
    note = "" if nl is not None else "no-LIDAR re-estimate not available"
    return fig, note


# ---------------------------------------------------------------- Fig. 3
def fig3(ctx: Context):
    best = None
    for si, s in enumerate(ctx.sessions):
        for p in s.predicts:
            if p.horizon_s and p.n_conditioning >= 3 and 0.08 <= p.swing_time <= 0.25:
                best = (si, p)
                break
        if best:
            break
    if best is None:
        for si, s in enumerate(ctx.sessions):
            if s.predicts:
                best = (si, s.predicts[len(s.predicts) // 2])
                break
    if best is None:
        return None, "Fig. 3 needs predict/hip"
    si, p = best
    s = ctx.sessions[si]
    h = np.asarray(p.horizon_s)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    t_toe_off = p.t - p.swing_time
    w_truth = s.truth.window(t_toe_off, t_toe_off + (h.max() if len(h) else 0.5) + 0.05) if s.has_truth else None
    for ax, mean, std, cond, col, lab in (
            (axs[0], p.thigh_angle_deg, p.thigh_angle_std, p.cond_thigh_angle_deg, "thigh_deg", "thigh angle, deg"),
            (axs[1], p.hip_height_m, p.hip_height_std, p.cond_hip_height_m, "hip_h", "hip height, m")):
        mean, std = np.asarray(mean), np.asarray(std)
        ax.fill_between(h, mean - 2 * std, mean + 2 * std, color="tab:blue", alpha=0.2, label="±2σ")
        ax.plot(h, mean, color="tab:blue", label="GP forecast")
        if cond and p.cond_time_s:
            ax.plot(p.cond_time_s, cond, "ko", ms=3, label="conditioning")
        if w_truth is not None and len(w_truth):
            ax.plot(w_truth["t"] - t_toe_off, w_truth[col], color="k", lw=1, alpha=0.7, label="truth")
        ax.axvline(p.swing_time, color="0.6", ls=":")
        ax.set_xlabel("swing time, s")
        ax.set_ylabel(lab)
    axs[0].legend(fontsize=8)
    fig.suptitle(f"Fig. 3: hip forecast at swing time {p.swing_time:.2f} s (swing {p.swing})")
    fig.tight_layout()
    return fig, ""


# ---------------------------------------------------------------- Fig. 4
def fig4(ctx: Context):
    best = None
    for s in ctx.sessions:
        if s.bounds:
            mid = [b for b in s.bounds if 0.05 <= (b.sample_s[0] if b.sample_s else 0) <= 0.2]
            best = (s, (mid or s.bounds)[0])
            break
    if best is None:
        return None, "Fig. 4 needs plan/bounds"
    s, b = best
    x = np.asarray(b.sample_s)
    plans = [p for p in s.plans if p.swing == b.swing and abs(p.t - b.t) < 0.011]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for ax, jb, name, mj in ((axs[0], b.knee, "knee", b.minjerk_knee_deg), (axs[1], b.ankle, "ankle", b.minjerk_ankle_deg)):
        for r, (lo, hi) in enumerate(zip(jb.region_lower, jb.region_upper)):
            lo, hi = np.asarray(lo, float), np.asarray(hi, float)
            on = r in jb.path
            ax.fill_between(x, lo, hi, where=np.isfinite(lo) & np.isfinite(hi), alpha=0.35 if on else 0.12,
                            color="tab:green" if on else "0.5", label=("regions on the Dijkstra path" if on else "regions")
                            if r == (jb.path[0] if on and jb.path else r) else None)
        ax.plot(x, jb.toe_lower, "-", color="tab:purple", lw=1, label="toe bound (lower, upper)")
        ax.plot(x, jb.toe_upper, "-", color="tab:purple", lw=1)
        ax.plot(x, jb.heel_lower, "-", color="tab:brown", lw=1, label="heel bound (lower, upper)")
        ax.plot(x, jb.heel_upper, "-", color="tab:brown", lw=1)
        ax.plot(x, jb.lower, "k--", lw=1, label="QP bounds")
        ax.plot(x, jb.upper, "k--", lw=1)
        if mj:
            ax.plot(x, mj, color=COLOR["minjerk"], lw=1.5, label="minimum jerk")
        if plans:
            from services.planning.spline import PiecewiseQuintic

            sp = PiecewiseQuintic.from_msg(getattr(plans[0], name))
            xs = np.linspace(x.min(), x.max(), 200)
            ax.plot(xs, np.degrees(sp.eval(xs)), color=COLOR["reactive"], lw=2, label="plan")
        ax.set_xlabel("swing time, s")
        ax.set_ylabel(f"{name} angle, deg")
        ax.set_title(name)
    axs[1].legend(fontsize=7, loc="best")
    fig.suptitle(f"Fig. 4: IK bounds, regions and plan, swing {b.swing} at t = {b.t:.2f} s")
    fig.tight_layout()
    return fig, ""


# ---------------------------------------------------------------- Fig. 5
def fig5(ctx: Context):
    cols: dict[str, list[Swing]] = {}
    for w in ctx.swings:
        s = ctx.sessions[w.session]
        if w.controller not in COLOR:
            continue
        e = s.elicitation
        cols.setdefault("trip elicitation" if e or e is None else "normal walking", []).append(w)
    if not cols:
        return None, "Fig. 5 needs swings with joint angles"
    order = [c for c in ("normal walking", "trip elicitation") if c in cols]
    fig, axs = plt.subplots(2, len(order), figsize=(5 * len(order), 6), squeeze=False, sharey="row")
    for ci, cname in enumerate(order):
        seen = set()
        for w in cols[cname][:400]:
            s = ctx.sessions[w.session]
            tb = s.truth if s.has_truth else s.joints
            win = tb.window(w.t0, w.t1)
            if len(win) < 2:
                continue
            u = (win["t"] - w.t0) / w.duration
            for ri, col in enumerate(("knee_deg", "ankle_deg")):
                axs[ri, ci].plot(u, win[col], color=COLOR[w.controller], lw=0.6, alpha=0.5,
                                 label=LABEL[w.controller] if (w.controller not in seen and ri == 0) else None)
            seen.add(w.controller)
        axs[0, ci].set_title(cname)
        axs[1, ci].set_xlabel("swing, fraction")
        axs[0, ci].legend(fontsize=8)
    axs[0, 0].set_ylabel("knee angle, deg")
    axs[1, 0].set_ylabel("ankle angle, deg")
    fig.suptitle("Fig. 5: knee and ankle swing trajectories per controller")
    fig.tight_layout()
    note = "" if len(order) == 2 else f"only {order[0]} recorded"
    return fig, note


# ---------------------------------------------------------------- Figs 6-7
def _kde_fig(ctx: Context, attr: str, xlabel: str, title: str):
    from scipy.stats import gaussian_kde

    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = 0
    bw = ctx.cfg["analysis.kde_bandwidth"] or None
    for c in ("reactive", "minjerk"):
        v = np.asarray([getattr(w, attr) for w in ctx.swings if w.controller == c], float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        drawn += 1
        if len(v) >= 2 and np.ptp(v) > 0:
            pad = 0.1 * np.ptp(v) + 1e-9
            xs = np.linspace(v.min() - 3 * pad, v.max() + 3 * pad, 300)
            ax.plot(xs, gaussian_kde(v, bw_method=bw)(xs), color=COLOR[c], label=f"{LABEL[c]} (n={len(v)})")
        ax.plot(v, np.zeros_like(v) - 0.002 * (1 if c == "reactive" else 2), "|", color=COLOR[c], ms=8,
                label=None if len(v) >= 2 and np.ptp(v) > 0 else f"{LABEL[c]} (n={len(v)})")
    if not drawn:
        plt.close(fig)
        return None, f"{title.split(':')[0]} needs swings"
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig, ""


def fig6(ctx: Context):
    return _kde_fig(ctx, "landing_knee_deg", "landing knee flexion, deg", "Fig. 6: KDE of the landing knee angle")


def fig7(ctx: Context):
    return _kde_fig(ctx, "grf_integral_ns", "∫|GRF| dt during swing, N·s", "Fig. 7: KDE of the swing GRF integral")


# ---------------------------------------------------------------- Fig. 8
def fig8(ctx: Context):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    drawn = 0
    for c in ("reactive", "minjerk"):
        ws = [w for w in ctx.swings if w.controller == c and math.isfinite(w.mean_toe_m) and math.isfinite(w.mean_hip_m)]
        if not ws:
            continue
        drawn += 1
        x = np.array([w.mean_hip_m for w in ws])
        y = np.array([w.mean_toe_m for w in ws])
        k = slope(x, y)
        ax.plot(x, y, "o", ms=3, alpha=0.6, color=COLOR[c],
                label=f"{LABEL[c]}" + (f" (slope {k:.2f})" if k is not None else ""))
        if k is not None:
            xs = np.linspace(x.min(), x.max(), 2)
            ax.plot(xs, y.mean() + k * (xs - x.mean()), color=COLOR[c], lw=1.5)
    if not drawn:
        plt.close(fig)
        return None, "Fig. 8 needs toe and hip heights (truth/leg or estimate/leg)"
    ax.set_xlabel("mean hip height in swing, m")
    ax.set_ylabel("mean toe height in swing, m")
    ax.set_title("Fig. 8: toe height against hip height")
    ax.legend(fontsize=8)
    return fig, ""


FIGURES: dict[str, Callable[[Context], tuple]] = {
    "fig2_ekf_sticks": fig2, "fig3_forecast": fig3, "fig4_bounds": fig4, "fig5_trajectories": fig5,
    "fig6_landing_knee_kde": fig6, "fig7_grf_integral_kde": fig7, "fig8_toe_vs_hip": fig8,
}


@dataclass
class Drawn:
    name: str
    png: bytes | None
    note: str


def draw_all(ctx: Context, out_dir: str | Path | None = None, dpi: int = 100) -> list[Drawn]:
    """Every figure as PNG bytes (and files in ``out_dir`` when given); skipped ones carry a note."""
    import io

    out = []
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    for name, fn in FIGURES.items():
        try:
            fig, note = fn(ctx)
        except Exception as e:  # noqa: BLE001 - one bad figure must not lose the others
            fig, note = None, f"failed: {type(e).__name__}: {e}"
        png = None
        if fig is not None:
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=dpi)
            plt.close(fig)
            png = buf.getvalue()
            if out_dir is not None:
                (Path(out_dir) / f"{name}.png").write_bytes(png)
        out.append(Drawn(name, png, note))
    return out


__all__ = ["Context", "Drawn", "FIGURES", "draw_all", "desired_joint_angles"]
