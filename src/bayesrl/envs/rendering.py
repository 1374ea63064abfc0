"""Drawing the domains' frames with pygame, as Gymnasium's classic-control environments do.

Each domain module draws its own picture (:meth:`~bayesrl.envs.core.BatchedCore.frame`) on a
:class:`Canvas`, a pygame surface with a world frame (x right, y up, a fixed number of
pixels per world unit), and returns it as an ``height x width x 3`` uint8 array.
:class:`Window` shows such frames for ``render_mode="human"``. pygame is the ``render``
extra (``pip install "bayesrl[render]"``), imported on the first frame.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled
from numpy.typing import NDArray

#: An RGB colour.
Colour = tuple[int, int, int]
Point = tuple[float, float] | Sequence[float] | NDArray[Any]


def import_pygame() -> tuple[Any, Any]:
    """``(pygame, pygame.gfxdraw)``, or a :class:`DependencyNotInstalled` saying what to install."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
        from pygame import gfxdraw
    except ImportError as error:  # pragma: no cover - the render extra installs pygame
        raise DependencyNotInstalled(
            'rendering needs pygame: pip install "bayesrl[render]" (or pip install pygame)'
        ) from error
    return pygame, gfxdraw


class Canvas:
    """A ``width x height`` pixel surface showing the world around ``origin``.

    World point ``origin`` sits at pixel ``anchor`` (default the centre) and one world unit
    is ``scale`` pixels; world y points up. Drawing calls take world coordinates, except where
    a size says ``_px``.

    Args:
        width, height: the frame's size in pixels.
        scale: pixels per world unit.
        origin: the world point at ``anchor``.
        anchor: its pixel position (default the centre of the frame).
        background: fill colour.
    """

    def __init__(
        self,
        width: int,
        height: int,
        scale: float,
        origin: Point = (0.0, 0.0),
        anchor: tuple[float, float] | None = None,
        background: Colour = (255, 255, 255),
    ) -> None:
        self.pygame, self.gfxdraw = import_pygame()
        self.width, self.height, self.scale = int(width), int(height), float(scale)
        self.origin = (float(origin[0]), float(origin[1]))
        self.anchor = (width / 2.0, height / 2.0) if anchor is None else anchor
        self.surface = self.pygame.Surface((self.width, self.height))
        self.surface.fill(background)

    def px(self, point: Point) -> tuple[float, float]:
        """The pixel position of a world point."""
        return (
            self.anchor[0] + (float(point[0]) - self.origin[0]) * self.scale,
            self.anchor[1] - (float(point[1]) - self.origin[1]) * self.scale,
        )

    def polygon(self, points: Iterable[Point], colour: Colour) -> None:
        """A filled, anti-aliased polygon."""
        pixels = [self.px(p) for p in points]
        self.gfxdraw.aapolygon(self.surface, pixels, colour)
        self.gfxdraw.filled_polygon(self.surface, pixels, colour)

    def bar(self, start: Point, end: Point, width: float, colour: Colour) -> None:
        """A straight bar of world ``width`` from ``start`` to ``end`` (a link, a pole)."""
        p, q = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        d = q - p
        length = float(np.hypot(*d))
        normal = np.array([-d[1], d[0]]) / length * width / 2 if length > 0 else np.zeros(2)
        self.polygon([p + normal, q + normal, q - normal, p - normal], colour)

    def line(self, start: Point, end: Point, colour: Colour, width_px: int = 1) -> None:
        """A line of ``width_px`` pixels."""
        self.pygame.draw.line(self.surface, colour, self.px(start), self.px(end), width_px)

    def polyline(self, points: Iterable[Point], colour: Colour, width_px: int = 1) -> None:
        """An open polyline through ``points`` (at least two)."""
        pixels = [self.px(p) for p in points]
        if len(pixels) >= 2:
            self.pygame.draw.lines(self.surface, colour, False, pixels, width_px)

    def circle(self, centre: Point, radius_px: float, colour: Colour, filled: bool = True) -> None:
        """A disc (or a ring) of ``radius_px`` pixels."""
        x, y = self.px(centre)
        r = max(1, round(radius_px))
        self.gfxdraw.aacircle(self.surface, round(x), round(y), r, colour)
        if filled:
            self.gfxdraw.filled_circle(self.surface, round(x), round(y), r, colour)

    def rect_px(self, left: float, top: float, width: float, height: float, colour: Colour) -> None:
        """A filled rectangle in pixel coordinates (top-left corner, size)."""
        self.pygame.draw.rect(self.surface, colour, (left, top, width, height))

    def to_array(self) -> NDArray[np.uint8]:
        """The frame, ``height x width x 3`` uint8."""
        return np.transpose(np.array(self.pygame.surfarray.pixels3d(self.surface)), (1, 0, 2))


class Window:
    """A pygame window showing frames at ``fps`` (``render_mode="human"``)."""

    def __init__(self, width: int, height: int, fps: int) -> None:
        self.pygame, _ = import_pygame()
        self.pygame.display.init()
        self.screen = self.pygame.display.set_mode((width, height))
        self.clock = self.pygame.time.Clock()
        self.fps = fps

    def show(self, frame: NDArray[np.uint8]) -> None:
        surface = self.pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1)))
        self.screen.blit(surface, (0, 0))
        self.pygame.event.pump()
        self.clock.tick(self.fps)
        self.pygame.display.flip()

    def close(self) -> None:
        self.pygame.display.quit()
