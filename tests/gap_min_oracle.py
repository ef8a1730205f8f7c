"""Oracle of Gap_min under RSU control, recomputed from a run's truth file (trajectories.parquet)
with pandas, independently of sim_harness.metrics: a control span is a run of consecutive steps of a
vehicle in `modes`; v_i0 is its speed at the span's first step; a step violates when SUMO's
bumper-to-bumper gap to the same-lane leader is below k x v_i0."""

from __future__ import annotations


def gap_min_masks(t, modes: tuple[str, ...] = ("commanded",), k: float = 2.0):
    """(violation, span start) boolean Series aligned with `t`, which is sorted by (vid, step)."""
    ctl = t["mode"].isin(modes)
    began = ctl & ~ctl.groupby(t["vid"]).shift(1, fill_value=False)
    v_i0 = t["speed"].where(began).groupby([t["vid"], began.groupby(t["vid"]).cumsum()]).transform("first")
    viol = ctl & (t["leader_gap"] >= 0) & (t["leader_gap"] < k * v_i0)
    return viol, began


def gap_min_episodes(traj, modes: tuple[str, ...] = ("commanded",), k: float = 2.0) -> tuple[int, int]:
    """(violation episodes, episodes inherited at control start): an episode starts where a step
    violates and the one before it did not; one that starts at a span's first step is inherited."""
    t = traj.sort_values(["vid", "step"])
    viol, began = gap_min_masks(t, modes, k)
    start = viol & ~viol.groupby(t["vid"]).shift(1, fill_value=False)
    return int((start & ~began).sum()), int((viol & began).sum())
