"""The milestone-set format: round trip and every validation case naming its culprit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from avail_torchrl.milestones import (
    Milestone,
    MilestoneGraph,
    MilestoneSetError,
    load_milestone_set,
    write_milestone_set,
)

from milestone_factory import GRAPH, make_examples


@pytest.fixture
def valid_set(tmp_path) -> Path:
    rng = np.random.default_rng(1)
    extra = {
        "cam0": rng.integers(0, 256, (3, 12, 12, 3), dtype=np.uint8),
        "cam1": rng.integers(0, 256, (3, 12, 12, 3), dtype=np.uint8),
        "state": rng.normal(size=(3, 4)).astype(np.float32),
    }
    return write_milestone_set(tmp_path / "task", GRAPH, make_examples(), [("grasp", extra)])


def test_round_trip_gives_the_same_tensors(tmp_path):
    examples = make_examples()
    ms = load_milestone_set(write_milestone_set(tmp_path / "task", GRAPH, examples))
    assert ms.graph == GRAPH
    assert ms.cameras == ("cam0", "cam1")
    assert ms.image_shape == (12, 12, 3)
    assert ms.state_dim == 4
    for z, name in enumerate(GRAPH.names):
        pos = ms.positives(name)
        assert pos["cam0"].dtype == torch.uint8 and pos["state"].dtype == torch.float32
        assert torch.equal(pos["cam0"], torch.from_numpy(examples[name]["cam0"]))
        assert torch.equal(pos["cam1"], torch.from_numpy(examples[name]["cam1"]))
        assert torch.equal(pos["state"], torch.from_numpy(examples[name]["state"]))
        assert (pos["milestone"] == z).all()
        assert (pos["next_milestone"] == GRAPH.next_index[z]).all()
    assert ms.counts() == {"reach": 5, "grasp": 6, "lift": 7}
    assert GRAPH.horizons.tolist() == [100, 50, 100]


def test_labelled_states_join_the_predictor_data(valid_set):
    ms = load_milestone_set(valid_set)
    assert ms.labelled.batch_size == torch.Size([3])
    assert (ms.labelled["milestone"] == -1).all()
    assert (ms.labelled["next_milestone"] == GRAPH.index("grasp")).all()
    data = ms.predictor_data()
    assert data.batch_size == torch.Size([18 + 3])


def test_write_refuses_to_clobber(valid_set):
    with pytest.raises(FileExistsError):
        write_milestone_set(valid_set, GRAPH, make_examples())


def edit_graph(root: Path, fn) -> None:
    doc = yaml.safe_load((root / "graph.yaml").read_text())
    fn(doc)
    (root / "graph.yaml").write_text(yaml.safe_dump(doc))


def milestone_entry(doc, name):
    return next(m for m in doc["milestones"] if m["name"] == name)


def expect_error(root: Path, *fragments: str) -> str:
    with pytest.raises(MilestoneSetError) as info:
        load_milestone_set(root)
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in: {msg}"
    return msg


def test_unknown_milestone_in_an_edge(valid_set):
    edit_graph(valid_set, lambda d: milestone_entry(d, "grasp").update(next="flip"))
    expect_error(valid_set, "graph.yaml", "'grasp'", "'flip'")


def test_sink_node(valid_set):
    edit_graph(valid_set, lambda d: milestone_entry(d, "lift").pop("next"))
    expect_error(valid_set, "'lift'", "sink")


def test_duplicate_names(valid_set):
    edit_graph(valid_set, lambda d: d["milestones"].append({"name": "reach", "next": "grasp"}))
    expect_error(valid_set, "duplicate", "'reach'")


@pytest.mark.parametrize("horizon", [0, -5, 2.5, "long", True])
def test_horizon_must_be_a_positive_integer(valid_set, horizon):
    edit_graph(valid_set, lambda d: milestone_entry(d, "grasp").update(horizon=horizon))
    expect_error(valid_set, "'grasp'", "horizon", "positive integer")


def test_yaml_syntax_error_names_the_line(valid_set):
    text = (valid_set / "graph.yaml").read_text().splitlines()
    text.insert(2, "  - name: [unclosed")
    (valid_set / "graph.yaml").write_text("\n".join(text))
    expect_error(valid_set, "graph.yaml:", "YAML syntax error")


def test_milestone_with_no_images(valid_set):
    for f in (valid_set / "grasp" / "cam0").glob("*.png"):
        f.unlink()
    expect_error(valid_set, "milestone 'grasp'", "no images", "cam0")


def test_camera_missing_for_a_milestone(valid_set):
    import shutil

    shutil.rmtree(valid_set / "lift" / "cam1")
    expect_error(valid_set, "milestone 'lift'", "camera 'cam1' is missing")


def test_images_of_different_sizes(valid_set):
    import cv2

    cv2.imwrite(str(valid_set / "grasp" / "cam1" / "0002.png"), np.zeros((16, 12, 3), np.uint8))
    expect_error(valid_set, "grasp/cam1/0002.png", "one size")


def test_images_with_other_channel_counts(valid_set):
    import cv2

    cv2.imwrite(str(valid_set / "reach" / "cam0" / "0001.png"), np.zeros((12, 12), np.uint8))
    expect_error(valid_set, "reach/cam0/0001.png", "channel", "RGB")


def test_truncated_png(valid_set):
    path = valid_set / "lift" / "cam0" / "0003.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    expect_error(valid_set, "lift/cam0/0003.png", "truncated")


def test_unreadable_png(valid_set):
    (valid_set / "reach" / "cam1" / "0000.png").write_text("not a png")
    expect_error(valid_set, "reach/cam1/0000.png", "not a readable PNG")


def test_states_with_wrong_length(valid_set):
    np.save(valid_set / "grasp" / "states.npy", np.zeros((2, 4), np.float32))
    expect_error(valid_set, "grasp/states.npy", "2 states for 6 images")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_states_with_nan_or_inf(valid_set, bad):
    states = np.load(valid_set / "lift" / "states.npy")
    states[4, 1] = bad
    np.save(valid_set / "lift" / "states.npy", states)
    expect_error(valid_set, "lift/states.npy", "NaN or inf", "row 4")


def test_states_present_for_some_milestones_only(valid_set):
    (valid_set / "reach" / "states.npy").unlink()
    expect_error(valid_set, "states.npy", "missing for: reach")


def test_cameras_with_different_image_counts(valid_set):
    (valid_set / "reach" / "cam1" / "0004.png").unlink()
    expect_error(valid_set, "milestone 'reach'", "different numbers of images")


def test_all_problems_reported_at_once(valid_set):
    (valid_set / "reach" / "cam1" / "0000.png").write_text("junk")
    np.save(valid_set / "lift" / "states.npy", np.zeros((1, 4), np.float32))
    msg = expect_error(valid_set, "reach/cam1/0000.png", "lift/states.npy")
    assert msg.count("\n  - ") == 2


def test_graph_object_refuses_bad_graphs():
    with pytest.raises(MilestoneSetError, match="sink"):
        MilestoneGraph((Milestone("a", None),))
    with pytest.raises(MilestoneSetError, match="'b'"):
        MilestoneGraph((Milestone("a", "b"),))
