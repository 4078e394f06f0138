"""Top-down ``rgb_array`` frames of the scenarios and episode files (GIF, MP4).

Frames are drawn with Pillow: arena walls in black, closed gates in dark red (open
gates as a thin grey line), the scenario's objects (switches, flags, goals,
targets, bays) and the robots, each filled with the colour of its current sub-task
(:data:`SUBTASK_PALETTE`, indexed by sub-task) and joined by grey edges of the
communication graph.

Examples:
    >>> from teamdfa.envs.multi_room import MultiRoom, MultiRoomConfig
    >>> env = MultiRoom(MultiRoomConfig(render_scale=20), seed=0)
    >>> frame = env.render()
    >>> frame.shape, frame.dtype.name
    ((48, 168, 3), 'uint8')
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "COLOURS",
    "SUBTASK_PALETTE",
    "Canvas",
    "RenderError",
    "ffmpeg_available",
    "record_episode",
    "render_scenario",
    "save_episode",
]

#: Named colours of switches, flags and other objects (RGB).
COLOURS: dict[str, tuple[int, int, int]] = {
    "Red": (220, 50, 47),
    "Green": (60, 170, 60),
    "Blue": (38, 110, 210),
    "Purple": (150, 70, 190),
    "Yellow": (235, 200, 20),
    "Orange": (245, 140, 30),
    "Violet": (130, 90, 220),
    "Cyan": (40, 180, 200),
    "Magenta": (210, 60, 150),
    "Brown": (140, 90, 50),
}

#: Fill colour of a robot pursuing sub-task ``i`` is ``SUBTASK_PALETTE[i % 10]`` (tab10).
SUBTASK_PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)


class RenderError(RuntimeError):
    """An episode file cannot be written (unknown format, missing encoder)."""


class Canvas:
    """A Pillow image with a metre-to-pixel transform (y axis up).

    Args:
        width, height: arena size in metres.
        scale: pixels per metre.
        pad: margin around the arena in metres.
    """

    def __init__(self, width: float, height: float, scale: int, pad: float = 0.2) -> None:
        from PIL import Image, ImageDraw

        self.scale, self.pad, self.height = scale, pad, height
        size = (round((width + 2 * pad) * scale), round((height + 2 * pad) * scale))
        self.image = Image.new("RGB", size, (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)

    def px(self, point: Sequence[float]) -> tuple[float, float]:
        """Pixel coordinates of a point in metres."""
        return (
            (point[0] + self.pad) * self.scale,
            (self.height - point[1] + self.pad) * self.scale,
        )

    def line(self, a, b, colour, width: int = 1) -> None:
        """A segment from ``a`` to ``b`` (metres)."""
        self.draw.line([self.px(a), self.px(b)], fill=colour, width=max(1, width))

    def circle(self, centre, radius: float, colour, filled: bool = True, width: int = 1) -> None:
        """A disc (or ring) of ``radius`` metres."""
        x, y = self.px(centre)
        r = max(1.0, radius * self.scale)
        box = [x - r, y - r, x + r, y + r]
        if filled:
            self.draw.ellipse(box, fill=colour, outline=(0, 0, 0), width=1)
        else:
            self.draw.ellipse(box, outline=colour, width=width)

    def square(self, centre, half: float, colour, filled: bool = True) -> None:
        """An axis-aligned square of half side ``half`` metres."""
        x, y = self.px(centre)
        h = max(1.0, half * self.scale)
        box = [x - h, y - h, x + h, y + h]
        self.draw.rectangle(box, fill=colour if filled else None, outline=colour, width=2)

    def flag(self, base, size: float, colour) -> None:
        """A pennant standing on ``base``."""
        x, y = self.px(base)
        s = max(3.0, size * self.scale)
        self.draw.line([(x, y), (x, y - 2 * s)], fill=(0, 0, 0), width=1)
        self.draw.polygon([(x, y - 2 * s), (x + 1.5 * s, y - 1.5 * s), (x, y - s)], fill=colour)

    def cross(self, centre, half: float, colour, width: int = 2) -> None:
        """An X mark."""
        x, y = self.px(centre)
        h = max(2.0, half * self.scale)
        self.draw.line([(x - h, y - h), (x + h, y + h)], fill=colour, width=width)
        self.draw.line([(x - h, y + h), (x + h, y - h)], fill=colour, width=width)

    def array(self) -> np.ndarray:
        """The frame as an ``(H, W, 3)`` uint8 array."""
        return np.asarray(self.image, dtype=np.uint8).copy()


def render_scenario(scenario: Any, env_index: int = 0, subtask_colours: Any = None) -> np.ndarray:
    """Draw copy ``env_index`` of a batched scenario; returns ``(H, W, 3)`` uint8.

    Args:
        scenario: a :class:`teamdfa.envs.base.Scenario`.
        env_index: which copy.
        subtask_colours: None (colour by the assigned sub-tasks), ``(n_agents,)``
            sub-task indices, or ``(n_agents, 3)`` RGB colours.
    """
    cfg = scenario.config
    width, height = scenario.arena
    canvas = Canvas(width, height, cfg.render_scale)
    e = int(env_index)
    pos = scenario.pos[e]
    for i, j in np.argwhere(np.triu(scenario.adjacency[e])):
        canvas.line(pos[i], pos[j], (200, 200, 200), 1)
    wall_px = max(2, round(2 * cfg.wall_radius * cfg.render_scale))
    for x0, y0, x1, y1 in scenario.walls:
        canvas.line((x0, y0), (x1, y1), (0, 0, 0), wall_px)
    for g, (x0, y0, x1, y1) in enumerate(scenario.gates):
        if scenario.gate_open[e, g]:
            canvas.line((x0, y0), (x1, y1), (190, 190, 190), 1)
        else:
            canvas.line((x0, y0), (x1, y1), (150, 20, 20), wall_px + 1)
    scenario._draw(canvas, e)
    colours = _robot_colours(scenario, e, subtask_colours)
    for r in range(scenario.n_agents):
        canvas.circle(pos[r], cfg.robot_radius, colours[r])
    return canvas.array()


def _robot_colours(scenario: Any, e: int, subtask_colours: Any) -> list[tuple[int, int, int]]:
    n = scenario.n_agents
    if subtask_colours is None:
        index = scenario.subtask_index[e]
        return [SUBTASK_PALETTE[int(i) % len(SUBTASK_PALETTE)] for i in index]
    array = np.asarray(subtask_colours)
    if array.shape == (n,) and array.dtype.kind in "iu":
        return [SUBTASK_PALETTE[int(i) % len(SUBTASK_PALETTE)] for i in array]
    if array.shape == (n, 3):
        return [tuple(int(c) for c in row) for row in array]
    raise RenderError(
        f"subtask_colours must be ({n},) sub-task indices or ({n}, 3) RGB, got shape {array.shape}"
    )


def ffmpeg_available() -> bool:
    """Whether an MP4 encoder (imageio-ffmpeg, PyAV or an ffmpeg binary) is installed."""
    import importlib.util

    return bool(
        importlib.util.find_spec("imageio_ffmpeg")
        or importlib.util.find_spec("av")
        or shutil.which("ffmpeg")
    )


def save_episode(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write frames to ``path``: ``.gif`` (Pillow) or ``.mp4`` (needs ffmpeg).

    Raises:
        RenderError: no frames, an unknown suffix, or MP4 without an encoder.
    """
    import importlib.util

    import imageio

    path = Path(path)
    if len(frames) == 0:
        raise RenderError(f"no frames to write to {path}")
    suffix = path.suffix.lower()
    stack = np.stack([np.asarray(f, dtype=np.uint8) for f in frames])
    if suffix == ".gif":
        imageio.v3.imwrite(path, stack, extension=".gif", duration=1000 / fps, loop=0)
    elif suffix == ".mp4":
        if importlib.util.find_spec("av"):
            imageio.v3.imwrite(path, stack, plugin="pyav", codec="libx264", fps=fps)
        elif importlib.util.find_spec("imageio_ffmpeg") or shutil.which("ffmpeg"):
            imageio.v2.mimwrite(path, list(stack), format="FFMPEG", fps=fps)
        else:
            raise RenderError(f"writing {path} needs ffmpeg: pip install imageio-ffmpeg")
    else:
        raise RenderError(f"unknown episode format {suffix!r} for {path}; use .gif or .mp4")
    return path


def record_episode(
    env: Any,
    policy: Callable[[np.ndarray], np.ndarray],
    path: str | Path | None = None,
    *,
    seed: int | None = None,
    max_steps: int | None = None,
    fps: int = 10,
) -> list[np.ndarray]:
    """Run one episode of a PettingZoo env with a team policy and collect its frames.

    Args:
        env: a :class:`teamdfa.envs.parallel.TeamParallelEnv` (``render_mode="rgb_array"``).
        policy: maps ``(n_agents, obs_dim)`` observations to ``(n_agents, 2)`` actions.
        path: also write the frames there (``.gif`` or ``.mp4``) when given.
        seed: reset seed; max_steps: stop earlier than the episode's truncation.
        fps: frames per second of the written file.
    """
    observations, _ = env.reset(seed=seed)
    frames = [env.render()]
    steps = 0
    while env.agents and (max_steps is None or steps < max_steps):
        obs = np.stack([observations[a] for a in env.possible_agents])
        actions = np.asarray(policy(obs))
        observations, *_ = env.step({a: actions[i] for i, a in enumerate(env.possible_agents)})
        frames.append(env.render())
        steps += 1
    if path is not None:
        save_episode(frames, path, fps=fps)
    return frames
