"""Pictures of scenes and episodes: top-down maps (objects in their label colours, the start and end of a
path, the path coloured by the running sub-goal, a legend of what is drawn) and episode videos (the
robot's view beside the map with the path so far).

One drawing code serves every picture: :func:`render_map` (what :func:`draw_map`,
``ObjectSearchEnv.top_down_map``, ``hiem-map``, ``hiem-reproduce``'s panels and ``hiem-video`` draw).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np

from hiem_envs.grid import ACTIONS, HEADINGS, N_HEADINGS, PoseGrid
from hiem_envs.scenes.catalogue import LABEL_IDS, LABELS, N_LABELS, OBJECT_LABELS
from hiem_envs.scenes.spec import SceneSpec

Color = tuple[int, int, int]
Pose = tuple[int, int, int]

# One colour per object label, in catalogue order. Picked greedily: each is the sRGB colour (lightness
# 25-85, chroma >= 20) farthest by CIEDE2000 from those before it and from the map's own colours (white,
# free cells, walls, door frames, goal cells), so any two differ by at least 14 (CIE76: 16); the hue wheel
# used before had pairs below 1 (the same green twice). Catalogue order puts a room's labels together, so
# the labels that share a room got the colours picked one after another, which lie far apart.
_OBJECT_COLORS: tuple[Color, ...] = (
    (0, 0, 255),
    (0, 153, 0),
    (0, 153, 255),
    (221, 0, 119),
    (221, 153, 0),
    (204, 136, 255),
    (0, 136, 136),
    (255, 68, 34),
    (204, 221, 51),
    (0, 238, 153),
    (0, 221, 255),
    (0, 85, 34),
    (119, 102, 136),
    (119, 0, 102),
    (136, 0, 34),
    (0, 102, 153),
    (102, 102, 0),
    (153, 153, 102),
    (187, 204, 255),
    (187, 34, 221),
    (187, 119, 119),
    (119, 187, 170),
    (102, 102, 255),
    (255, 119, 187),
    (68, 68, 136),
    (238, 153, 102),
    (238, 204, 136),
    (119, 68, 85),
    (204, 102, 0),
    (85, 204, 0),
    (204, 0, 17),
    (85, 119, 85),
    (170, 136, 170),
    (255, 34, 85),
    (170, 136, 102),
    (119, 136, 170),
)
# nothing, wall, floor, ceiling, door frame
_STRUCTURE_COLORS: tuple[Color, ...] = ((0, 0, 0), (60, 60, 60), (235, 235, 235), (200, 200, 200), (120, 80, 50))
WHITE: Color = (255, 255, 255)
#: Free cells (where the robot may stand).
FREE_COLOR: Color = (222, 232, 222)
#: Free cells from which the target counts as found.
GOAL_COLOR: Color = (250, 200, 200)
#: The start marker's fill (a white disc in a black ring).
START_COLOR: Color = WHITE
#: The end (robot) marker's fill (a black triangle pointing along the heading, white rim).
END_COLOR: Color = (0, 0, 0)
#: The path of a policy without sub-goals, and the outline of every path.
PATH_COLOR: Color = (40, 40, 40)
#: The path while the sub-goal is "random" (the backup option, label -1).
RANDOM_COLOR: Color = (150, 150, 150)
_TEXT: Color = (0, 0, 0)
_ROOM_TEXT: Color = (85, 85, 85)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def label_colors() -> np.ndarray:
    """The RGB colour of every label id, (N_LABELS, 3) uint8: structure in greys and brown, each object in a colour
    of its own (maps, legends, paths and segmentation views share them)."""
    return _LABEL_COLORS.copy()


_LABEL_COLORS = np.array(_STRUCTURE_COLORS + _OBJECT_COLORS, dtype=np.uint8)
assert len(_LABEL_COLORS) == N_LABELS and len(_OBJECT_COLORS) == len(OBJECT_LABELS)


def subgoal_color(subgoal: int) -> Color:
    """The path colour while ``subgoal`` runs: its label's map colour, :data:`RANDOM_COLOR` for -1.

    :param subgoal: a label id, or -1 for "random"
    """
    sg = int(subgoal)
    if sg == -1:
        return RANDOM_COLOR
    if not 0 <= sg < N_LABELS:
        raise ValueError(f"sub-goal {sg} is not a label id: valid are -1 (random) and 0..{N_LABELS - 1}")
    return tuple(int(c) for c in _LABEL_COLORS[sg])  # type: ignore[return-value]


def subgoal_name(subgoal: int) -> str:
    """``"random"`` for -1, else the label's name.

    :param subgoal: a label id, or -1
    """
    return "random" if int(subgoal) == -1 else LABELS[int(subgoal)]


def subgoal_palette(subgoals: Sequence[int]) -> dict[int, Color]:
    """The path colour of each sub-goal of ``subgoals``, in order of first appearance (see :func:`subgoal_color`).

    :param subgoals: sub-goal label ids along a trajectory (-1: "random")
    """
    return {int(sg): subgoal_color(sg) for sg in dict.fromkeys(int(s) for s in subgoals)}


class LegendEntry(NamedTuple):
    """One row of a map's legend.

    :param kind: ``"start"``, ``"end"``, ``"robot"``, ``"goal"``, ``"object"``, ``"path"``, ``"header"``
        or ``"subgoal"``
    :param text: what the row says
    :param color: the swatch's colour
    :param label: the label id of an ``"object"`` or ``"subgoal"`` row (-1: random), else None
    """

    kind: str
    text: str
    color: Color
    label: int | None = None


@dataclass
class MapPicture:
    """A drawn map and where its parts lie (for callers that compose pictures, and for tests).

    :param image: the whole picture, RGB uint8: the title above, the map and the legend side by side
    :param map_box: (x, y, width, height) of the map inside ``image``
    :param legend_box: (x, y, width, height) of the legend inside ``image`` (width 0: none)
    :param legend: the legend's rows, top to bottom and column after column
    :param title_lines: the title as wrapped into lines
    :param scale: pixels per metre
    :param cell: cell size in metres
    """

    image: np.ndarray
    map_box: tuple[int, int, int, int]
    legend_box: tuple[int, int, int, int]
    legend: list[LegendEntry] = field(default_factory=list)
    title_lines: list[str] = field(default_factory=list)
    scale: float = 40.0
    cell: float = 0.2

    def pixel(self, pose: Sequence[int]) -> tuple[int, int]:
        """(x, y) in ``image`` of the centre of ``pose``'s cell.

        :param pose: (cell x, cell y[, heading])
        """
        x, y, _, h = self.map_box
        return x + int(round((pose[0] + 0.5) * self.cell * self.scale)), y + int(
            round(h - (pose[1] + 0.5) * self.cell * self.scale)
        )


class _Frame:
    """Metres to pixels on a map of ``height`` pixels (y up in the scene, down in the image)."""

    def __init__(self, grid: PoseGrid, scale: float, height: int) -> None:
        self.cell, self.scale, self.height = grid.cell, float(scale), height
        self.cell_px = grid.cell * scale
        # line widths and marker sizes follow the cell's size in pixels (12 px at the default 60 px/m)
        self.outline = max(3, int(round(self.cell_px * 0.45)))
        self.inner = max(1, self.outline - 2)
        self.start_r = max(4, int(round(self.cell_px * 0.65)))
        self.end_r = max(5, int(round(self.cell_px * 0.9)))

    def px(self, x: float, y: float) -> tuple[int, int]:
        return int(round(x * self.scale)), int(round(self.height - y * self.scale))

    def center(self, pose: Sequence[int]) -> tuple[int, int]:
        return self.px((pose[0] + 0.5) * self.cell, (pose[1] + 0.5) * self.cell)


def _check_subgoals(trajectory: Sequence[Pose], subgoals: Sequence[int] | None) -> None:
    if subgoals is None:
        return
    n = len(trajectory)
    if len(subgoals) not in (max(n - 1, 0), n):
        raise ValueError(
            f"subgoals has {len(subgoals)} entries for a trajectory of {n} poses: give one per step ({n - 1}, "
            f"the sub-goal that chose each action) or one per pose ({n}, the last one ignored)"
        )
    for sg in subgoals:
        subgoal_color(sg)  # a clear error for an id that is not a label


def _moving_segments(trajectory: Sequence[Pose], subgoals: Sequence[int] | None) -> list[tuple[int, int | None]]:
    """(step, sub-goal) of the steps that change cell: turns and bumps draw no line."""
    return [
        (i, None if subgoals is None else int(subgoals[i]))
        for i in range(len(trajectory) - 1)
        if tuple(trajectory[i][:2]) != tuple(trajectory[i + 1][:2])
    ]


def drawn_subgoals(
    trajectory: Sequence[Pose], subgoals: Sequence[int], grid: PoseGrid, size: tuple[float, float], scale: float = 40
) -> list[int]:
    """The sub-goals whose colour shows somewhere on the drawn path, in order of first appearance.

    A sub-goal that only ran while the robot turned or bumped draws no line, and one whose whole
    stretch a later stretch covers no longer shows: the legend leaves both out.

    :param trajectory: poses, in order
    :param subgoals: the sub-goal of each step (or of each pose)
    :param grid: the scene's pose grid
    :param size: the scene's (width, depth) in metres
    :param scale: pixels per metre, as the map is drawn
    """
    _check_subgoals(trajectory, subgoals)
    w, h = int(size[0] * scale), int(size[1] * scale)
    frame = _Frame(grid, scale, h)
    segments = _moving_segments(trajectory, subgoals)
    owner = np.full((h, w), -1, dtype=np.int32)
    for k, (i, _) in enumerate(segments):  # later segments paint over earlier ones, as on the map
        cv2.line(owner, frame.center(trajectory[i]), frame.center(trajectory[i + 1]), k, frame.inner)
    shown = np.unique(owner[owner >= 0])
    first: dict[int, int] = {}
    for k in shown:
        first.setdefault(int(segments[int(k)][1]), int(k))  # type: ignore[arg-type]
    return sorted(first, key=first.__getitem__)


def episode_title(
    scene: str,
    target: str | None = None,
    steps: int | None = None,
    shortest: int | None = None,
    found: bool | None = None,
    agent: str | None = None,
    step: int | None = None,
) -> str:
    """``"HIEM | apartment: find refrigerator | 41 steps, shortest 41 | success"``; parts that are None are left out.

    :param scene: the scene's name
    :param target: the target's label
    :param steps: the episode's length in actions
    :param shortest: the shortest path from its start, in actions
    :param found: the outcome (None: not shown)
    :param agent: who walked the path
    :param step: the step shown, for a video frame (``"step 3 of 41"``)
    """
    parts = [agent] if agent else []
    parts.append(f"{scene}: find {target}" if target else scene)
    if steps is not None:
        count = f"step {step} of {steps}" if step is not None else f"{steps} steps"
        parts.append(count + (f", shortest {shortest}" if shortest is not None else ""))
    if found is not None:
        parts.append("success" if found else "failure")
    return " | ".join(parts)


def _wrap(text: str, width: int, font_scale: float) -> list[str]:
    """Lines of ``text`` no wider than ``width`` pixels, broken at " | " and then at spaces."""
    lines: list[str] = []
    for chunk in _greedy(text.split(" | "), " | ", width, font_scale):
        if cv2.getTextSize(chunk, _FONT, font_scale, 1)[0][0] <= width:
            lines.append(chunk)
        else:
            lines.extend(_greedy(chunk.split(" "), " ", width, font_scale))
    return lines


def _greedy(words: list[str], sep: str, width: int, font_scale: float) -> list[str]:
    lines: list[str] = []
    for word in words:
        if lines and cv2.getTextSize(lines[-1] + sep + word, _FONT, font_scale, 1)[0][0] <= width:
            lines[-1] += sep + word
        else:
            lines.append(word)
    return lines


def render_map(
    spec: SceneSpec,
    grid: PoseGrid,
    robot: Pose | None = None,
    trajectory: Sequence[Pose] | None = None,
    subgoals: Sequence[int] | None = None,
    goal_cells: np.ndarray | None = None,
    scale: float = 40,
    legend: bool = True,
    title: str | None = None,
    target: str | None = None,
    reserve: Sequence[Pose] | None = None,
    end_label: str = "end",
    legend_objects: bool = True,
) -> MapPicture:
    """Draw a scene from above (y points up), with the parts' places: see :func:`draw_map`.

    :param spec: the scene
    :param grid: its pose grid (free cells are shaded)
    :param robot: the robot's pose, a black triangle; drawn only without a trajectory (the path's end
        marker is where the robot stands then)
    :param trajectory: poses visited, in order: a white disc marks the start, a black triangle the end,
        and the path is drawn above both
    :param subgoals: the running sub-goal's label id (-1: "random") of each step, or of each pose (as
        ``hiem_sb3.reproduce.rollout`` gives them; the last is ignored): each step's line takes its
        sub-goal's map colour; None: one dark line
    :param goal_cells: (n, 2) cells from which the target counts as found, shaded pink
    :param scale: pixels per metre
    :param legend: draw a legend (beside the map, no taller than it) of what is drawn
    :param title: text above the map, wrapped to the picture's width (see :func:`episode_title`)
    :param target: the target's name, for the goal cells' legend row
    :param reserve: poses whose path room names keep clear of (default: ``trajectory``; a video passes
        the whole episode so the names stay put)
    :param end_label: the legend's name for the path's end marker (a video's frames say "robot")
    :param legend_objects: list every object drawn in the legend; False: only the target's (panels tiled side
        by side, which would each repeat the same object rows)
    """
    trajectory = [tuple(int(v) for v in p) for p in trajectory] if trajectory else []  # type: ignore[misc]
    _check_subgoals(trajectory, subgoals)
    colors = label_colors()
    w, h = int(spec.size[0] * scale), int(spec.size[1] * scale)
    frame = _Frame(grid, scale, h)
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    # free cells (1) and goal cells (2), looked up for every pixel at once
    state = np.zeros((int(grid.cells[:, 0].max()) + 2, int(grid.cells[:, 1].max()) + 2), dtype=np.uint8)
    state[grid.cells[:, 0], grid.cells[:, 1]] = 1
    has_goals = goal_cells is not None and len(goal_cells) > 0
    if has_goals:
        goal_cells = np.asarray(goal_cells, dtype=np.intp).reshape(-1, 2)
        state[goal_cells[:, 0], goal_cells[:, 1]] = 2
    cx = np.minimum(((np.arange(w) + 0.5) / frame.cell_px).astype(np.intp), state.shape[0] - 1)
    cy = np.minimum(((h - np.arange(h) - 0.5) / frame.cell_px).astype(np.intp), state.shape[1] - 1)
    cells = state[cx[None, :], cy[:, None]]
    img[cells == 1], img[cells == 2] = FREE_COLOR, GOAL_COLOR
    order = sorted(spec.objects, key=lambda o: max(p.pos[2] + p.half_extents()[2] for p in o.parts))
    for obj in order:  # lowest first, so what stands on a table shows
        if obj.label in ("floor", "ceiling"):
            continue
        color = tuple(int(c) for c in colors[LABEL_IDS[obj.label]])
        for part in obj.parts:
            hx, hy, _ = part.half_extents()
            if part.shape == "box":
                cv2.rectangle(
                    img,
                    frame.px(part.pos[0] - hx, part.pos[1] + hy),
                    frame.px(part.pos[0] + hx, part.pos[1] - hy),
                    color,
                    -1,
                )
            else:
                cv2.circle(img, frame.px(part.pos[0], part.pos[1]), max(1, int(hx * scale)), color, -1)
    # room names go where they cover nothing: no furniture, wall, goal cell, path or marker
    busy = ~(np.all(img == WHITE, axis=2) | np.all(img == FREE_COLOR, axis=2))
    keep_clear = list(reserve) if reserve is not None else trajectory
    _mark_path(busy, keep_clear, frame)
    if robot is not None and not trajectory:
        cv2.circle(busy.view(np.uint8), frame.center(robot), frame.end_r + 2, 1, -1)
    for text, org in _room_labels(spec, frame, busy):
        cv2.putText(img, text, org, _FONT, 0.42, _ROOM_TEXT, 1, cv2.LINE_AA)
    if trajectory:
        # the markers' fills under the path (a short path stays visible), their rims above it (a long
        # path that crosses its start many times does not hide it)
        _draw_start(img, frame.center(trajectory[0]), frame.start_r, ring=False)
        _draw_robot(img, trajectory[-1], frame, rim=False)
        _draw_path(img, trajectory, subgoals, frame)
        _draw_start(img, frame.center(trajectory[0]), frame.start_r, fill=False)
        _draw_robot(img, trajectory[-1], frame, fill=False)
    elif robot is not None:
        _draw_robot(img, robot, frame)
    entries: list[LegendEntry] = []
    if legend:
        entries = _legend_entries(
            spec, grid, scale, trajectory, subgoals, robot, has_goals, target, end_label, legend_objects
        )
    panel = _legend_panel(entries, h) if entries else np.zeros((h, 0, 3), dtype=np.uint8)
    body = np.full((h, w + panel.shape[1], 3), 255, dtype=np.uint8)
    body[:, :w] = img
    body[: panel.shape[0], w:] = panel
    lines = _wrap(title, body.shape[1] - 12, 0.5) if title else []
    title_h = 10 + 22 * len(lines) if lines else 0
    out = np.full((title_h + h, body.shape[1], 3), 255, dtype=np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(out, line, (6, 24 + 22 * i), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)
    out[title_h : title_h + h, : body.shape[1]] = body
    return MapPicture(
        image=out,
        map_box=(0, title_h, w, h),
        legend_box=(w, title_h, panel.shape[1], panel.shape[0]),
        legend=entries,
        title_lines=lines,
        scale=float(scale),
        cell=grid.cell,
    )


def draw_map(spec: SceneSpec, grid: PoseGrid, *args: Any, **kwargs: Any) -> np.ndarray:
    """Draw a scene from above as an RGB uint8 image: the picture of :func:`render_map`, which takes the same arguments.

    :param spec: the scene
    :param grid: its pose grid
    :param args: :func:`render_map`'s further arguments (robot, trajectory, subgoals, goal_cells, scale, legend, ...)
    :param kwargs: the same by name
    """
    return render_map(spec, grid, *args, **kwargs).image


def env_picture(
    env: Any,
    trajectory: Sequence[Pose] | None = None,
    subgoals: Sequence[int] | None = None,
    scale: float = 60,
    *,
    agent: str | None = None,
    title: bool | str = True,
    legend: bool = True,
    robot: bool = True,
    goals: bool = True,
    legend_objects: bool = True,
) -> MapPicture:
    """The map of an ObjectSearch-v0 env's scene, for its current target: see ``ObjectSearchEnv.top_down_map``.

    :param env: the env (wrapped or not)
    :param trajectory: poses visited, in order
    :param subgoals: the running sub-goal of each step (or pose)
    :param scale: pixels per metre
    :param agent: who walked the path, first in the title
    :param title: True: scene, target, steps, shortest path and outcome (:func:`episode_title`); a string: that
        text; False: none
    :param legend: draw the legend
    :param robot: mark the robot's current pose when there is no trajectory
    :param goals: shade the cells from which the target counts as found
    :param legend_objects: list every object in the legend; False: only the target's
    """
    base = env.unwrapped
    target, grid = int(base.target), base.grid
    mask = base.goal_masks[target]
    goal_cells = grid.cells[mask.reshape(-1, N_HEADINGS).any(axis=1)] if goals else None
    text: str | None = title if isinstance(title, str) else None
    if title is True:
        if trajectory:
            start, end = grid.index_of(*trajectory[0]), grid.index_of(*trajectory[-1])
            text = episode_title(
                base.spec_scene.name,
                LABELS[target],
                steps=len(trajectory) - 1,
                shortest=int(base.distances[target][start]),
                found=bool(mask[end]),
                agent=agent,
            )
        else:
            text = episode_title(base.spec_scene.name, LABELS[target] if goals else None, agent=agent)
    return render_map(
        base.spec_scene,
        grid,
        robot=base.pose if robot else None,
        trajectory=trajectory,
        subgoals=subgoals,
        goal_cells=goal_cells,
        scale=scale,
        legend=legend,
        title=text,
        target=LABELS[target],
        legend_objects=legend_objects,
    )


def _mark_path(mask: np.ndarray, poses: Sequence[Pose], frame: _Frame) -> None:
    """Mark on ``mask`` (bool) the band a path and its markers take."""
    if not poses:
        return
    m = mask.view(np.uint8)
    points = np.array([frame.center(p) for p in poses], dtype=np.int32)
    cv2.polylines(m, [points], False, 1, frame.outline + 4)
    for p in (poses[0], poses[-1]):
        cv2.circle(m, frame.center(p), frame.end_r + 2, 1, -1)


def _room_labels(spec: SceneSpec, frame: _Frame, busy: np.ndarray) -> list[tuple[str, tuple[int, int]]]:
    """Each room's name and text origin: the free spot nearest the room's centre, else the least covered."""
    integral = cv2.integral(busy.view(np.uint8))
    out = []
    for room in spec.rooms:
        text = room.type.replace("_", " ")
        (tw, th), base = cv2.getTextSize(text, _FONT, 0.42, 1)
        bw, bh = tw + 4, th + base + 4  # the text's box with a margin
        x0, y1 = frame.px(room.bounds[0], room.bounds[1])
        x1, y0 = frame.px(room.bounds[2], room.bounds[3])
        xs = np.arange(max(x0, 0), min(x1, busy.shape[1]) - bw + 1, 2)
        ys = np.arange(max(y0, 0), min(y1, busy.shape[0]) - bh + 1, 2)
        if xs.size == 0 or ys.size == 0:
            continue  # a room too small for its name
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        covered = integral[yy + bh, xx + bw] - integral[yy, xx + bw] - integral[yy + bh, xx] + integral[yy, xx]
        dist = np.hypot(xx + bw / 2 - (x0 + x1) / 2, yy + bh / 2 - (y0 + y1) / 2)
        best = np.unravel_index(np.lexsort((dist.ravel(), covered.ravel()))[0], covered.shape)
        out.append((text, (int(xx[best]) + 2, int(yy[best]) + 2 + th)))
    return out


def _draw_start(img: np.ndarray, center: tuple[int, int], r: int, ring: bool = True, fill: bool = True) -> None:
    if fill:
        cv2.circle(img, center, r, START_COLOR, -1, cv2.LINE_AA)
    if ring:
        cv2.circle(img, center, r, (0, 0, 0), max(2, r // 4), cv2.LINE_AA)


def _triangle(center: tuple[int, int], heading: int, r: float) -> np.ndarray:
    """A triangle around ``center`` pointing along ``heading`` (image y points down)."""
    dx, dy = HEADINGS[int(heading)]
    x, y, dy = center[0], center[1], -dy
    pts = [(x + dx * r, y + dy * r), (x - dx * r * 0.6 - dy * r * 0.75, y - dy * r * 0.6 + dx * r * 0.75)]
    pts.append((x - dx * r * 0.6 + dy * r * 0.75, y - dy * r * 0.6 - dx * r * 0.75))
    return np.array(pts, dtype=np.int32)


def _draw_robot(img: np.ndarray, pose: Pose, frame: _Frame, rim: bool = True, fill: bool = True) -> None:
    pts = _triangle(frame.center(pose), pose[2], frame.end_r)
    if fill:
        cv2.fillPoly(img, [pts], END_COLOR, cv2.LINE_AA)
    if rim:
        cv2.polylines(img, [pts], True, END_COLOR, 2, cv2.LINE_AA)


def _draw_path(img: np.ndarray, trajectory: Sequence[Pose], subgoals: Sequence[int] | None, frame: _Frame) -> None:
    segments = _moving_segments(trajectory, subgoals)
    ends = [(frame.center(trajectory[i]), frame.center(trajectory[i + 1])) for i, _ in segments]
    for a, b in ends:  # every outline first, so one step's outline does not cut the line before it
        cv2.line(img, a, b, PATH_COLOR, frame.outline, cv2.LINE_AA)
    for (a, b), (_, sg) in zip(ends, segments, strict=True):
        cv2.line(img, a, b, PATH_COLOR if sg is None else subgoal_color(sg), frame.inner, cv2.LINE_AA)


def _legend_entries(
    spec: SceneSpec,
    grid: PoseGrid,
    scale: float,
    trajectory: Sequence[Pose],
    subgoals: Sequence[int] | None,
    robot: Pose | None,
    goals: bool,
    target: str | None,
    end_label: str = "end",
    objects: bool = True,
) -> list[LegendEntry]:
    colors = label_colors()
    entries = []
    if trajectory:
        entries += [LegendEntry("start", "start", START_COLOR), LegendEntry("end", end_label, END_COLOR)]
    elif robot is not None:
        entries.append(LegendEntry("robot", "robot", END_COLOR))
    if goals:
        entries.append(LegendEntry("goal", f"{target} found here" if target else "target found here", GOAL_COLOR))
    drawn_labels = _labels_drawn(spec)
    for name in OBJECT_LABELS:
        if name in drawn_labels and (objects or name == target):
            lab = LABEL_IDS[name]
            entries.append(LegendEntry("object", name, tuple(int(c) for c in colors[lab]), lab))  # type: ignore[arg-type]
    if subgoals is None:
        if _moving_segments(trajectory, None):
            entries.append(LegendEntry("path", "path", PATH_COLOR))
    else:
        shown = drawn_subgoals(trajectory, subgoals, grid, spec.size, scale)
        if shown:  # after the objects: a video's legend grows at its end, the rows above stay put
            entries.append(LegendEntry("header", "path: running sub-goal", _TEXT))
            entries += [LegendEntry("subgoal", subgoal_name(sg), subgoal_color(sg), sg) for sg in shown]
    return entries


_ROW, _PAD, _LEGEND_FONT = 16, 6, 0.4


def _legend_columns(entries: Sequence[LegendEntry], height: int) -> list[list[LegendEntry]]:
    """Entries in columns of at most as many rows as ``height`` holds; a header never ends a column."""
    rows = max(2, (height - 2 * _PAD) // _ROW)
    columns: list[list[LegendEntry]] = [[]]
    for entry in entries:
        if len(columns[-1]) >= rows or (entry.kind == "header" and len(columns[-1]) >= rows - 1):
            columns.append([])
        columns[-1].append(entry)
    return [c for c in columns if c]


def legend_size(entries: Sequence[LegendEntry], height: int) -> tuple[int, int]:
    """(width, height) in pixels of the legend of ``entries`` beside a map ``height`` pixels tall.

    :param entries: the legend's rows
    :param height: the map's height
    """
    columns = _legend_columns(entries, height)
    widths = [_column_width(c) for c in columns]
    return sum(widths) + _PAD, min(height, 2 * _PAD + _ROW * max(len(c) for c in columns))


def _column_width(column: Sequence[LegendEntry]) -> int:
    return 8 + max(
        cv2.getTextSize(e.text, _FONT, _LEGEND_FONT, 1)[0][0] + (0 if e.kind == "header" else 26) for e in column
    )


def _legend_panel(entries: Sequence[LegendEntry], height: int) -> np.ndarray:
    """The legend as an image no taller than ``height``."""
    width, panel_h = legend_size(entries, height)
    panel = np.full((panel_h, width, 3), 255, dtype=np.uint8)
    x = _PAD
    for column in _legend_columns(entries, height):
        for i, entry in enumerate(column):
            y = _PAD + _ROW * i + _ROW // 2  # the row's middle
            text_x = x if entry.kind == "header" else x + 26
            _swatch(panel, entry, (x + 10, y))
            cv2.putText(panel, entry.text, (text_x, y + 5), _FONT, _LEGEND_FONT, _TEXT, 1, cv2.LINE_AA)
        x += _column_width(column)
    return panel


def _swatch(img: np.ndarray, entry: LegendEntry, center: tuple[int, int]) -> None:
    x, y = center
    if entry.kind == "start":
        _draw_start(img, center, 6)
    elif entry.kind in ("end", "robot"):
        pts = _triangle(center, 0, 8)
        cv2.fillPoly(img, [pts], END_COLOR, cv2.LINE_AA)
    elif entry.kind in ("goal", "object"):
        cv2.rectangle(img, (x - 7, y - 6), (x + 7, y + 6), entry.color, -1)
        if entry.kind == "goal":
            cv2.rectangle(img, (x - 7, y - 6), (x + 7, y + 6), (150, 150, 150), 1)
    elif entry.kind in ("path", "subgoal"):
        cv2.line(img, (x - 9, y), (x + 9, y), PATH_COLOR, 5, cv2.LINE_AA)
        cv2.line(img, (x - 9, y), (x + 9, y), entry.color, 3, cv2.LINE_AA)


def save_png(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG.

    :param path: file to write
    :param image: (H, W, 3) RGB
    """
    if not cv2.imwrite(os.fspath(path), np.ascontiguousarray(image[..., ::-1])):
        raise OSError(f"could not write {path}")


# ----------------------------------------------------------------------------- episode videos
def episode_frames(
    env: Any,
    poses: Sequence[Pose],
    observations: Sequence[dict[str, Any]],
    subgoals: Sequence[int] | None = None,
    actions: Sequence[int] | None = None,
    agent: str | None = None,
    scale: float = 50,
    view_size: int = 128,
) -> Iterator[np.ndarray]:
    """The frames of an episode's video, one per pose: the robot's RGB and segmentation views (upscaled,
    nearest) and the running sub-goal on the left, the map with the path so far on the right, a title
    with the step (and, on the last frame, the outcome) above. Every frame has the same size (even).

    :param env: the ObjectSearch-v0 env the episode ran in, still on its target (wrapped or not)
    :param poses: the poses, from the start to the end
    :param observations: the observation at each pose (``segmentation`` may be a predicted one)
    :param subgoals: the running sub-goal of each step (or pose), None for a flat policy
    :param actions: the action of each step, None to leave them out
    :param agent: who acts, first in the title
    :param scale: the map's pixels per metre
    :param view_size: the views' width and height in pixels (at least the observation's; rounded down to a
        multiple of it)
    """
    poses = [tuple(int(v) for v in p) for p in poses]  # type: ignore[misc]
    if not poses:
        raise ValueError("poses is empty: give at least the start")
    if len(observations) != len(poses):
        raise ValueError(f"observations has {len(observations)} entries for {len(poses)} poses: give one per pose")
    if actions is not None and len(actions) != len(poses) - 1:
        raise ValueError(f"actions has {len(actions)} entries for {len(poses)} poses: give one per step")
    _check_subgoals(poses, subgoals)
    base = env.unwrapped
    target, grid = int(base.target), base.grid
    mask = base.goal_masks[target]
    goal_cells = grid.cells[mask.reshape(-1, N_HEADINGS).any(axis=1)]
    shortest = int(base.distances[target][grid.index_of(*poses[0])])
    found = bool(mask[grid.index_of(*poses[-1])])
    return _frames(base, poses, observations, subgoals, actions, agent, scale, view_size, goal_cells, shortest, found)


def _frames(
    base: Any,
    poses: list[Pose],
    observations: Sequence[dict[str, Any]],
    subgoals: Sequence[int] | None,
    actions: Sequence[int] | None,
    agent: str | None,
    scale: float,
    view_size: int,
    goal_cells: np.ndarray,
    shortest: int,
    found: bool,
) -> Iterator[np.ndarray]:
    grid, spec, name, steps = base.grid, base.spec_scene, LABELS[int(base.target)], len(poses) - 1
    views_w = _views_width(observations[0], view_size)
    # one size for every frame: the widest legend and the tallest title of the episode
    h = int(spec.size[1] * scale)
    legend_w = 0
    for t in range(len(poses)):
        sgs = None if subgoals is None else list(subgoals[:t])
        entries = _legend_entries(spec, grid, scale, poses[: t + 1], sgs, None, True, name, "robot")
        legend_w = max(legend_w, legend_size(entries, h)[0])
    map_w = int(spec.size[0] * scale) + legend_w
    width = views_w + map_w
    titles = [
        episode_title(spec.name, name, steps, shortest, found if t == steps else None, agent, step=t)
        for t in range(len(poses))
    ]
    title_h = 10 + 22 * max(len(_wrap(s, width - 12, 0.5)) for s in titles)
    views_h = _views_height(observations[0], view_size)
    height = title_h + max(h, views_h)
    width, height = width + width % 2, height + height % 2  # mp4v wants even sizes
    colors = label_colors()
    for t, obs in enumerate(observations):
        sgs = None if subgoals is None else list(subgoals[:t])
        picture = render_map(
            spec,
            grid,
            trajectory=poses[: t + 1],
            subgoals=sgs,
            goal_cells=goal_cells,
            scale=scale,
            title=None,
            target=name,
            reserve=poses,
            end_label="robot",
        )
        out = np.full((height, width, 3), 255, dtype=np.uint8)
        for i, line in enumerate(_wrap(titles[t], width - 12, 0.5)):
            cv2.putText(out, line, (6, 24 + 22 * i), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)
        running = None if subgoals is None or t >= len(subgoals) or t == steps else int(subgoals[t])
        action = None if actions is None or t == steps else int(actions[t])
        views = _views_panel(obs, colors, view_size, views_w, running, action, found if t == steps else None)
        out[title_h : title_h + views.shape[0], : views.shape[1]] = views
        img = picture.image
        out[title_h : title_h + img.shape[0], views_w : views_w + img.shape[1]] = img
        yield out


def _labels_drawn(spec: SceneSpec) -> set[str]:
    return {o.label for o in spec.objects if o.label not in ("floor", "ceiling")}


def _view_factor(obs: dict[str, Any], view_size: int) -> int:
    return max(1, int(view_size) // int(np.asarray(obs["rgb"]).shape[1]))


def _views_width(obs: dict[str, Any], view_size: int) -> int:
    return np.asarray(obs["rgb"]).shape[1] * _view_factor(obs, view_size) + 2 * _PAD + 4


def _views_height(obs: dict[str, Any], view_size: int) -> int:
    return 2 * (np.asarray(obs["rgb"]).shape[0] * _view_factor(obs, view_size) + 20) + 20 + 4 * 18 + _PAD


def _views_panel(
    obs: dict[str, Any],
    colors: np.ndarray,
    view_size: int,
    width: int,
    subgoal: int | None,
    action: int | None,
    found: bool | None,
) -> np.ndarray:
    """The RGB and segmentation views, upscaled (nearest), with the running sub-goal and the next action under them."""
    k = _view_factor(obs, view_size)
    rgb = np.asarray(obs["rgb"], dtype=np.uint8)
    seg = colors[np.asarray(obs["segmentation"], dtype=np.intp)]
    panel = np.full((_views_height(obs, view_size), width, 3), 255, dtype=np.uint8)
    y = 0
    for caption, view in (("RGB", rgb), ("segmentation", seg)):
        big = np.kron(view, np.ones((k, k, 1), dtype=np.uint8))
        cv2.putText(panel, caption, (_PAD, y + 15), _FONT, _LEGEND_FONT, _TEXT, 1, cv2.LINE_AA)
        panel[y + 20 : y + 20 + big.shape[0], _PAD : _PAD + big.shape[1]] = big
        y += 20 + big.shape[0]
    lines: list[tuple[str, Color | None]] = []  # a caption, then its value with a swatch of the path's colour
    if subgoal is not None:
        lines += [("running sub-goal:", None), (subgoal_name(subgoal), subgoal_color(subgoal))]
    if action is not None:
        lines += [("next action:", None), ("  " + ACTIONS[action].replace("_", " "), None)]
    if found is not None:
        lines.append(("target found" if found else "target not found", None))
    for i, (text, color) in enumerate(lines):
        ty = y + 20 + 18 * i
        x = _PAD
        if color is not None:
            cv2.line(panel, (x, ty - 4), (x + 14, ty - 4), PATH_COLOR, 5, cv2.LINE_AA)
            cv2.line(panel, (x, ty - 4), (x + 14, ty - 4), color, 3, cv2.LINE_AA)
            x += 20
        cv2.putText(panel, text, (x, ty), _FONT, _LEGEND_FONT, _TEXT, 1, cv2.LINE_AA)
    return panel


__all__ = [
    "END_COLOR",
    "FREE_COLOR",
    "GOAL_COLOR",
    "PATH_COLOR",
    "RANDOM_COLOR",
    "START_COLOR",
    "LegendEntry",
    "MapPicture",
    "draw_map",
    "drawn_subgoals",
    "env_picture",
    "episode_frames",
    "episode_title",
    "label_colors",
    "legend_size",
    "main",
    "render_map",
    "save_png",
    "subgoal_color",
    "subgoal_name",
    "subgoal_palette",
]


def main(argv: Sequence[str] | None = None) -> None:
    """``hiem-map``: write the top-down map of a scene as PNG.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    import argparse

    import gymnasium as gym

    parser = argparse.ArgumentParser(description="Draw the top-down map of an ObjectSearch-v0 scene.")
    parser.add_argument("--scene", default="apartment", help="preset name, int seed or scene .json path")
    parser.add_argument("--target", default=None, help="target whose goal cells are shaded (default: none)")
    parser.add_argument("--out", default="map.png", help="PNG file to write")
    parser.add_argument("--scale", type=float, default=60, help="pixels per metre (default 60)")
    args = parser.parse_args(argv)
    scene: str | int = int(args.scene) if args.scene.isdigit() else args.scene
    env = gym.make("ObjectSearch-v0", scene=scene)
    try:
        options = {"target": args.target} if args.target else None
        env.reset(seed=0, options=options)
        picture = env_picture(env, scale=args.scale, robot=False, goals=bool(args.target))
        save_png(args.out, picture.image)
    finally:
        env.close()
    print(f"wrote {args.out}")
