"""The avail-milestones command: validate, show, and capture from a fake video source."""

from __future__ import annotations

import io
import subprocess
import sys

import cv2
import numpy as np
import pytest

from avail_torchrl.milestones import load_milestone_set
from avail_torchrl.milestones.capture import MilestoneCapture, stdin_keys
from avail_torchrl.milestones.cli import main

from milestone_factory import GRAPH, make_examples


@pytest.fixture
def valid_set(tmp_path):
    from avail_torchrl.milestones import write_milestone_set

    return write_milestone_set(tmp_path / "task", GRAPH, make_examples(size=16))


def run_cli(*args, stdin=None):
    return subprocess.run(
        [sys.executable, "-m", "avail_torchrl.milestones.cli", *map(str, args)],
        capture_output=True,
        text=True,
        input=stdin,
        timeout=120,
    )


def test_validate_prints_a_summary(valid_set):
    res = run_cli("validate", valid_set)
    assert res.returncode == 0, res.stderr
    for name in GRAPH.names:
        assert name in res.stdout
    assert "16x16x3" in res.stdout and "cam0, cam1" in res.stdout


def test_validate_refuses_a_bad_set_without_traceback(valid_set):
    (valid_set / "grasp" / "cam0" / "0001.png").write_bytes(b"\x89PNG broken")
    res = run_cli("validate", valid_set)
    assert res.returncode == 2
    assert "grasp/cam0/0001.png" in res.stderr
    assert "Traceback" not in res.stderr


def test_show_writes_a_contact_sheet(valid_set, tmp_path):
    out = tmp_path / "sheet.png"
    assert main(["show", str(valid_set), "-o", str(out), "--samples", "2"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100 and img.std() > 1


def write_fake_video(path, n_frames=12, size=(64, 48), seed=0):
    """A synthetic camera: an MJPG file whose frames differ from each other."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert writer.isOpened()
    for i in range(n_frames):
        frame = np.full((size[1], size[0], 3), 20 * i % 255, np.uint8)
        cv2.circle(frame, (5 + 4 * i, 20), 6, (0, 0, 255), -1)
        writer.write(frame)
    writer.release()
    return path


def test_capture_session_writes_a_valid_set(tmp_path):
    cams = [write_fake_video(tmp_path / f"v{i}.avi", seed=i) for i in range(2)]
    out = tmp_path / "captured"
    session = MilestoneCapture([str(c) for c in cams], out, ["grasp", "lift"], image_size=24)
    session.run(stdin_keys(io.StringIO("ssnspsq")), log=lambda m: None)
    ms = load_milestone_set(out)
    assert ms.cameras == ("cam0", "cam1")
    assert ms.counts() == {"grasp": 3, "lift": 1}
    assert ms.image_shape == (24, 24, 3)
    assert ms.graph.milestones[0].next == "lift" and ms.graph.milestones[1].next == "grasp"
    first, second = ms.positives("grasp")["cam0"][:2]
    assert not np.array_equal(first.numpy(), second.numpy())  # consecutive frames saved


def test_capture_command_through_stdin(tmp_path):
    cam = write_fake_video(tmp_path / "v.avi")
    out = tmp_path / "captured"
    res = run_cli(
        "capture",
        "--camera",
        cam,
        "--milestones",
        "a,b",
        "--out",
        out,
        "--image-size",
        20,
        stdin="snssq",
    )
    assert res.returncode == 0, res.stderr
    assert load_milestone_set(out).counts() == {"a": 1, "b": 2}


def test_capture_refuses_an_unopenable_camera(tmp_path):
    res = run_cli(
        "capture", "--camera", tmp_path / "nope.avi", "--milestones", "a", "--out", tmp_path / "o"
    )
    assert res.returncode == 2
    assert "nope.avi" in res.stderr and "Traceback" not in res.stderr
