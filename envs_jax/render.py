"""Matplotlib pictures of the occluded crosswalk: one scene, a strip of frames, an animated GIF.

What a frame shows: the road with its two lanes, the crosswalk, the obstacle and the area it
hides from the car's sensor (shaded), the goal line, the car, and every pedestrian: solid when
the car sees it (with its observed, noisy position as a cross), dashed and marked "?" when it is
hidden behind the obstacle. Pedestrians' arrows show their current speed.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display needed

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402

from envs_jax import crosswalk as cw  # noqa: E402

COLOURS = {
    "ground": "#e9eddf",
    "road": "#5b5f66",
    "marking": "#f4f4f0",
    "walkway": "#d8d2c4",
    "obstacle": "#7a6650",
    "shadow": "#1b1b2f",
    "car": "#d1362f",
    "ped_seen": "#1f6fb4",
    "ped_hidden": "#8a8a8a",
    "goal": "#2e9b4e",
}
ACTION_NAMES = {-4.0: "brake hard", -2.0: "brake", 0.0: "hold", 2.0: "accelerate"}


def _numpy_state(state) -> dict:
    return {k: np.asarray(getattr(state, k)) for k in cw.CrosswalkState.__dataclass_fields__}


def shadow_polygon(front: tuple[float, float], obstacle, reach: float = 200.0) -> np.ndarray:
    """The region hidden behind the obstacle from ``front``: (4, 2) polygon vertices.

    The two silhouette corners (extreme bearings seen from the front) and their projections
    far away; together with the obstacle itself this is exactly the occluded area.
    """
    x0, x1, y0, y1 = obstacle
    corners = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], float)
    rays = corners - np.asarray(front, float)
    bearing = np.arctan2(rays[:, 1], rays[:, 0])
    lo, hi = corners[np.argmin(bearing)], corners[np.argmax(bearing)]
    far = lambda c: (
        np.asarray(front) + reach * (c - np.asarray(front)) / np.linalg.norm(c - np.asarray(front))
    )
    return np.array([lo, far(lo), far(hi), hi])


def draw_background(ax, params: cw.CrosswalkParams) -> None:
    length, lane = params.road
    centre, width, walk_lo, walk_hi = params.crosswalk
    road_lo, road_hi = -lane / 2, -lane / 2 + 2 * lane  # two lanes above y = -1.5
    ax.set_facecolor(COLOURS["ground"])
    ax.add_patch(
        patches.Rectangle((0, road_lo), length, road_hi - road_lo, color=COLOURS["road"], zorder=0)
    )
    for y in (road_lo, road_hi):
        ax.plot([0, length], [y, y], color=COLOURS["marking"], lw=1.5, zorder=1)
    ax.plot(
        [0, length],
        [road_lo + lane] * 2,
        color=COLOURS["marking"],
        lw=1.2,
        ls=(0, (6, 5)),
        zorder=1,
    )
    # The walkway beyond the road and the zebra stripes on it.
    ax.add_patch(
        patches.Rectangle(
            (centre - width / 2, walk_lo),
            width,
            walk_hi - walk_lo,
            color=COLOURS["walkway"],
            zorder=0.5,
        )
    )
    ax.add_patch(
        patches.Rectangle(
            (centre - width / 2, road_lo),
            width,
            road_hi - road_lo,
            color=COLOURS["road"],
            zorder=0.6,
        )
    )
    for y in np.arange(road_lo + 0.25, road_hi - 0.2, 1.0):
        ax.add_patch(
            patches.Rectangle(
                (centre - width / 2 + 0.4, y), width - 0.8, 0.5, color=COLOURS["marking"], zorder=1
            )
        )
    ax.plot([params.goal_x] * 2, [road_lo, road_hi], color=COLOURS["goal"], lw=2, ls="--", zorder=2)
    ax.text(
        params.goal_x + 0.4,
        road_hi - 0.6,
        "goal",
        color=COLOURS["goal"],
        fontsize=8,
        va="top",
        zorder=2,
    )
    x0, x1, y0, y1 = params.obstacle
    ax.add_patch(
        patches.FancyBboxPatch(
            (x0, y0),
            x1 - x0,
            y1 - y0,
            boxstyle="round,pad=0,rounding_size=0.3",
            fc=COLOURS["obstacle"],
            ec="#4a3d30",
            lw=1.2,
            hatch="//",
            zorder=4,
        )
    )
    ax.text(
        (x0 + x1) / 2,
        (y0 + y1) / 2,
        "obstacle",
        color="white",
        fontsize=7,
        ha="center",
        va="center",
        zorder=5,
    )
    ax.set_xlim(0, length)
    ax.set_ylim(walk_lo, walk_hi)
    ax.set_aspect("equal")
    ax.set_xlabel("x along the road (m)")
    ax.set_ylabel("y across (m)")


def draw_scene(
    ax,
    state,
    params: cw.CrosswalkParams,
    obs: np.ndarray | None = None,
    action: int | None = None,
    outcome: str | None = None,
    title: str | None = None,
) -> None:
    """Draw one state (a single, unbatched ``CrosswalkState``) on ``ax``.

    ``obs``: the observation the car received in this state (its last row if a k-Markov
    history), to draw the noisy observed pedestrian positions. ``action``: the index the car
    takes next; ``outcome``: "crash" / "success" / "timeout", shown in the caption.
    """
    s = _numpy_state(state)
    draw_background(ax, params)
    front = (float(s["ego_x"]) + params.ego_length / 2, 0.0)
    shade = shadow_polygon(front, params.obstacle)
    ax.add_patch(
        patches.Polygon(shade, closed=True, fc=COLOURS["shadow"], alpha=0.22, lw=0, zorder=3)
    )
    for corner in (shade[0], shade[3]):
        ax.plot(
            [front[0], corner[0]],
            [front[1], corner[1]],
            color=COLOURS["shadow"],
            lw=0.7,
            ls=":",
            alpha=0.6,
            zorder=3,
        )

    # The car, with a windshield to show its heading.
    x, w, h = float(s["ego_x"]), params.ego_length, params.ego_width
    colour = "#111111" if outcome == "crash" else COLOURS["car"]
    ax.add_patch(
        patches.FancyBboxPatch(
            (x - w / 2, -h / 2),
            w,
            h,
            boxstyle="round,pad=0,rounding_size=0.35",
            fc=colour,
            ec="#7a1c17",
            lw=1.2,
            zorder=6,
        )
    )
    ax.add_patch(
        patches.Rectangle(
            (x + w / 2 - 1.2, -h / 2 + 0.2), 0.6, h - 0.4, fc="#cfe3f3", ec="none", zorder=7
        )
    )

    seen = np.asarray(cw.visible(state, params))
    observed_y = None
    if obs is not None:
        row = np.asarray(obs)
        row = row[-1] if row.ndim == 2 else row
        observed_y = row[2::2] * params.obs_scale[2]
    size = params.ped_size
    for i in np.flatnonzero(s["present"]):
        px, py, pv = float(s["ped_x"][i]), float(s["ped_y"][i]), float(s["ped_v"][i])
        style = (
            dict(fc=COLOURS["ped_seen"], ec="#0d3b66", lw=1.0, alpha=1.0)
            if seen[i]
            else dict(fc="white", ec=COLOURS["ped_hidden"], lw=1.2, ls="--", alpha=0.9)
        )
        ax.add_patch(
            patches.FancyBboxPatch(
                (px - size / 2, py - size / 2),
                size,
                size,
                boxstyle="round,pad=0,rounding_size=0.45",
                zorder=8,
                **style,
            )
        )
        if pv > 0:
            ax.annotate(
                "",
                xy=(px, py + size / 2 + pv),
                xytext=(px, py + size / 2),
                arrowprops=dict(
                    arrowstyle="->", lw=1.0, color=COLOURS["ped_seen"] if seen[i] else "#999999"
                ),
                zorder=8,
            )
        if not seen[i]:
            ax.text(px, py, "?", ha="center", va="center", fontsize=8, color="#555555", zorder=9)
        elif observed_y is not None:
            ax.plot(px, observed_y[i], marker="x", ms=5, mew=1.3, color="#0d3b66", zorder=9)

    caption = [
        f"t = {int(s['t']) * params.decision_period:.1f} s",
        f"v = {float(s['ego_v']):.1f} m/s",
    ]
    if action is not None:
        accel = params.accelerations[int(action)]
        caption.append(f"next: {accel:+.0f} m/s² ({ACTION_NAMES.get(accel, '')})")
    if outcome:
        caption.append(outcome.upper())
    ax.text(
        0.6,
        -9.4,
        "   ".join(caption),
        fontsize=8,
        va="bottom",
        bbox=dict(fc="white", ec="#bbbbbb", alpha=0.9, boxstyle="round"),
        zorder=10,
    )
    if title:
        ax.set_title(title, fontsize=10)


def _legend(fig) -> None:
    handles = [
        patches.Patch(fc=COLOURS["car"], label="ego car"),
        patches.Patch(fc=COLOURS["ped_seen"], label="pedestrian, seen"),
        patches.Patch(fc="white", ec=COLOURS["ped_hidden"], ls="--", label="pedestrian, hidden"),
        plt.Line2D([], [], marker="x", ls="", color="#0d3b66", label="observed position"),
        patches.Patch(fc=COLOURS["shadow"], alpha=0.22, label="hidden from the sensor"),
        patches.Patch(fc=COLOURS["obstacle"], label="obstacle"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8, frameon=False)


def _outcome(episode, t: int) -> str | None:
    if t != episode.length:
        return None
    for flag in ("crash", "success", "timeout"):
        if bool(episode.infos[flag][-1]):
            return flag
    return None


def scene_figure(state, params, obs=None, action=None, title=None):
    """A figure of one state."""
    fig, ax = plt.subplots(figsize=(11, 4.8))
    draw_scene(ax, state, params, obs=obs, action=action, title=title)
    _legend(fig)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


def episode_strip(episode, params, frames: int = 6, title: str | None = None):
    """A column of evenly spaced frames of a recorded ``dcjax.evaluate.Episode``."""
    times = np.unique(np.linspace(0, episode.length, min(frames, episode.length + 1)).round())
    fig, axes = plt.subplots(len(times), 1, figsize=(11, 3.3 * len(times)), squeeze=False)
    for ax, t in zip(axes[:, 0], times.astype(int), strict=True):
        action = episode.actions[t] if t < episode.length else None
        draw_scene(
            ax,
            episode.state(t),
            params,
            obs=episode.observations[t],
            action=action,
            outcome=_outcome(episode, t),
        )
        if ax is not axes[-1, 0]:
            ax.set_xlabel("")
    if title:
        fig.suptitle(title, fontsize=12)
    _legend(fig)
    fig.tight_layout(rect=(0, 0.03, 1, 0.98))
    return fig


def episode_gif(episode, params, path: Path, fps: int = 4, title: str | None = None) -> Path:
    """An animated GIF of a recorded episode, one frame per decision step; the last frame
    stays on screen a second longer.

    Each frame is drawn once and handed to Pillow: matplotlib's ``FuncAnimation`` with its
    ``PillowWriter`` drew every frame three times (a 47-step episode's GIF: 29 s before, 11 s
    now, both under a profiler)."""
    from PIL import Image  # matplotlib's own dependency

    fig, ax = plt.subplots(figsize=(10, 4.4))
    _legend(fig)
    # Fixed margins, the same for every frame (tight_layout would move the axes between them).
    fig.subplots_adjust(left=0.07, right=0.99, top=0.93, bottom=0.17)
    images = []
    for t in range(episode.length + 1):
        ax.clear()
        action = episode.actions[t] if t < episode.length else None
        draw_scene(
            ax,
            episode.state(t),
            params,
            obs=episode.observations[t],
            action=action,
            outcome=_outcome(episode, t),
            title=title,
        )
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB"))
    plt.close(fig)
    frame_ms = round(1000 / fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=[frame_ms] * episode.length + [frame_ms + 1000],
        loop=0,
    )
    return path
