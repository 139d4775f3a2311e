"""Live capture of milestone snapshots from real cameras through OpenCV.

A person poses robot and object in a milestone, presses a key, and every camera's
current frame is saved into that milestone's folders (paper: "the user can place the
robot and object in the desired position and capture a set of image snapshots").

Keys (single key presses on a terminal; characters of a pipe otherwise):
``s`` or space saves a snapshot, ``n``/``p`` switch to the next/previous milestone,
``q`` quits. On quit a ``graph.yaml`` is written if the folder has none (each milestone's
``next`` is the following one, cyclically: edit it to the task's real edges).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import yaml

from avail_torchrl.milestones.format import GRAPH_FILE, Milestone, MilestoneGraph

KEY_SNAPSHOT = ("s", " ")
KEY_NEXT = "n"
KEY_PREV = "p"
KEY_QUIT = "q"


def square_resize(frame_bgr: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop a BGR frame to a square and resize it to ``size`` (RGB ``uint8`` out)."""
    h, w = frame_bgr.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    crop = frame_bgr[top : top + side, left : left + side]
    img = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., ::-1])


def open_source(source: str | int) -> cv2.VideoCapture:
    """Open a camera by device index (``"0"``) or by URL / file path."""
    src: str | int = int(source) if isinstance(source, str) and source.isdigit() else source
    cap = cv2.VideoCapture(src)
    if not cap.isOpened():
        raise OSError(f"camera source {source!r} could not be opened")
    return cap


class MilestoneCapture:
    """Saves snapshots of several cameras into a milestone-set folder.

    Args:
        sources: camera device indices or URLs; camera ``i`` is saved as ``cam{i}``.
        out_dir: the milestone-set folder (created; existing images are kept and
            new ones numbered after them).
        milestones: milestone names, in order.
        image_size: saved images are centre-cropped squares of this side (paper: 84).
    """

    def __init__(
        self,
        sources: Sequence[str | int],
        out_dir: str | os.PathLike,
        milestones: Sequence[str],
        image_size: int = 84,
    ) -> None:
        if not milestones:
            raise ValueError("give at least one milestone name")
        self.out_dir = Path(out_dir)
        self.milestones = list(milestones)
        self.image_size = image_size
        self.cameras = [f"cam{i}" for i in range(len(sources))]
        self.caps = [open_source(s) for s in sources]
        self.current = 0

    @property
    def milestone(self) -> str:
        return self.milestones[self.current]

    def grab(self) -> list[np.ndarray]:
        """The latest frame of every camera, as saved images."""
        frames = []
        for cam, cap in zip(self.cameras, self.caps, strict=True):
            ok, frame = cap.read()
            if not ok or frame is None:
                raise OSError(f"{cam}: no frame from its source")
            frames.append(square_resize(frame, self.image_size))
        return frames

    def count(self, milestone: str | None = None) -> int:
        folder = self.out_dir / (milestone or self.milestone) / self.cameras[0]
        return len(list(folder.glob("*.png"))) if folder.is_dir() else 0

    def snapshot(self) -> int:
        """Save all cameras into the current milestone; returns its new image count."""
        frames = self.grab()
        index = self.count()
        for cam, img in zip(self.cameras, frames, strict=True):
            folder = self.out_dir / self.milestone / cam
            folder.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(folder / f"{index:04d}.png"), img[..., ::-1]):
                raise OSError(f"could not write {folder / f'{index:04d}.png'}")
        return index + 1

    def step_milestone(self, delta: int) -> str:
        self.current = (self.current + delta) % len(self.milestones)
        return self.milestone

    def finish(self) -> Path:
        """Release the cameras and write ``graph.yaml`` if there is none."""
        for cap in self.caps:
            cap.release()
        path = self.out_dir / GRAPH_FILE
        if not path.exists():
            names = self.milestones
            graph = MilestoneGraph(
                tuple(Milestone(n, names[(i + 1) % len(names)]) for i, n in enumerate(names))
            )
            doc = graph.to_yaml_dict()
            doc["cameras"] = self.cameras
            self.out_dir.mkdir(parents=True, exist_ok=True)
            path.write_text(yaml.safe_dump(doc, sort_keys=False))
        return path

    def run(self, keys: Iterable[str], log=print) -> None:
        """Drive the capture from a stream of key presses until ``q`` or the stream ends."""
        log(f"milestone '{self.milestone}' ({self.count()} images); keys: s=save n/p=switch q=quit")
        try:
            for key in keys:
                if key in KEY_SNAPSHOT:
                    log(f"saved {self.milestone} #{self.snapshot()}")
                elif key in (KEY_NEXT, KEY_PREV):
                    name = self.step_milestone(1 if key == KEY_NEXT else -1)
                    log(f"milestone '{name}' ({self.count()} images)")
                elif key == KEY_QUIT:
                    break
        finally:
            log(f"wrote {self.finish()}")


@contextmanager
def _single_keys(stream):
    """Put a terminal in cbreak mode so each key press arrives alone."""
    if not stream.isatty():
        yield
        return
    import termios
    import tty

    fd = stream.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def stdin_keys(stream=None) -> Iterable[str]:
    """Yield key presses from standard input (single keys on a terminal)."""
    stream = stream or sys.stdin
    with _single_keys(stream):
        while True:
            ch = stream.read(1)
            if not ch:
                return
            yield ch
