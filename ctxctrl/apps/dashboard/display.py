"""How a page shows a run: which controllers' inputs saturated, as a table (:func:`saturation_frame`) and as a
warning (:func:`saturation_message`), and the episodes of a comparison figure told apart by their line styles
(:func:`episode_styles`).
"""

from __future__ import annotations

import numpy as np

from ...sim.style import EPISODE_COLOR

__all__ = ["saturation_frame", "saturation_message", "EPISODE_DASHES", "episode_styles"]


def saturation_frame(trajectories) -> "pd.DataFrame":  # noqa: F821
    """Per controller: episodes, episodes that saturated, saturated samples (any input) and per input."""
    import pandas as pd

    rows = []
    for t in trajectories:
        sat = np.asarray(t.saturated, bool)  # (B, N, n_u)
        any_input = sat.any(axis=2)
        row = {
            "controller": t.name,
            "episodes": t.batch_size,
            "episodes saturated": int(any_input.any(axis=1).sum()),
            "saturated samples": int(any_input.sum()),
            "most in one episode": int(any_input.sum(axis=1).max()) if t.batch_size else 0,
        }
        for j, sig in enumerate(t.plant.inputs):
            row[f"{sig.name} saturated samples"] = int(sat[..., j].sum())
        rows.append(row)
    return pd.DataFrame(rows)


def saturation_message(trajectories) -> str | None:
    """A warning naming every controller whose inputs saturated, with counts; None when none did."""
    frame = saturation_frame(trajectories)
    hit = frame[frame["saturated samples"] > 0]
    if hit.empty:
        return None
    per = []
    for _, row in hit.iterrows():
        inputs = [
            c.split(" saturated")[0]
            for c in frame.columns
            if c.endswith(" saturated samples") and c != "saturated samples" and row[c] > 0
        ]
        per.append(
            f"{row['controller']}: {row['saturated samples']} samples in {row['episodes saturated']} of "
            f"{row['episodes']} episodes ({', '.join(inputs)}; at most {row['most in one episode']} in one)"
        )
    return (
        "Inputs saturated (the controller asked for more than the actuator gives; the output may miss y_d "
        "meanwhile): " + "; ".join(per) + "."
    )


EPISODE_DASHES = ("solid", "dash", "dot", "dashdot", "longdash", "longdashdot", "5px 2px", "1px 4px")


def episode_styles(fig, trajectories, episodes) -> None:
    """Tell the episodes of :func:`ctxctrl.sim.trajectory.comparison_figure` apart, in place: each episode's lines
    get their own dash style (:data:`EPISODE_DASHES`; a controller keeps its colour) and the legend one entry
    per episode naming it, in :data:`~ctxctrl.sim.style.EPISODE_COLOR` (no signal's or controller's).
    Nothing changes for one episode."""
    episodes = list(episodes)
    if len(episodes) < 2 or not trajectories:
        return
    per_episode = 1 + trajectories[0].plant.n_inputs  # comparison_figure: the output, then each input
    names = {t.name for t in trajectories}
    seen: dict = {}
    for trace in fig.data:
        if trace.legendgroup in names:
            j = seen.get(trace.legendgroup, 0) // per_episode
            seen[trace.legendgroup] = seen.get(trace.legendgroup, 0) + 1
            trace.update(line_dash=EPISODE_DASHES[j % len(EPISODE_DASHES)])
    for j, ep in enumerate(episodes):
        dash = EPISODE_DASHES[j % len(EPISODE_DASHES)]
        fig.add_scatter(
            x=[None], y=[None], mode="lines", name=f"episode {ep}", line=dict(color=EPISODE_COLOR, dash=dash)
        )
