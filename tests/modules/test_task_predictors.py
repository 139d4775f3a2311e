"""Task predictors: naive schedule, oracle, learned p(z|s) (training, save/load, factory)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from avail_torchrl.milestones.format import (
    Milestone,
    MilestoneGraph,
    load_milestone_set,
    write_milestone_set,
)
from avail_torchrl.modules.task_predictors import (
    LearnedTaskPredictor,
    NaiveTaskPredictor,
    OracleTaskPredictor,
    make_task_predictor,
)
from avail_torchrl.transforms.task_switch import TaskSwitch

from toy_envs import ToyPixelEnv

K = 3


def test_naive_cycles_in_order():
    p = NaiveTaskPredictor(K)
    td = TensorDict({"milestone": torch.tensor([-1, 0, 1, 2])}, [4])
    assert p(td).tolist() == [0, 1, 2, 0]
    assert p(TensorDict({}, [2])).tolist() == [0, 0]  # no previous milestone yet
    p = NaiveTaskPredictor(K, order=[2, 0])  # milestone 1 not practised
    assert p(TensorDict({"milestone": torch.tensor([-1, 2, 0, 1])}, [4])).tolist() == [2, 0, 2, 2]
    graph = MilestoneGraph((Milestone("a", "c"), Milestone("b", "a"), Milestone("c", "b")))
    p = NaiveTaskPredictor(K, order=graph.next_index, follow_edges=True)
    assert p(TensorDict({"milestone": torch.tensor([-1, 0, 1, 2])}, [4])).tolist() == [0, 2, 0, 1]
    with pytest.raises(ValueError):
        NaiveTaskPredictor(K, order=[0, 5])


def test_oracle_reads_env_key():
    p = OracleTaskPredictor(K)
    assert p(TensorDict({"oracle_milestone": torch.tensor([[1], [2]])}, [2])).tolist() == [1, 2]
    with pytest.raises(KeyError, match="oracle_milestone"):
        p(TensorDict({"state": torch.zeros(2, 3)}, [2]))


def toy_images(n: int, seed: int, size: int = 16):
    """Toy-env observations of random points, labelled by the point's x in 3 bands."""
    env = ToyPixelEnv(image_size=size, batch_size=(n,), seed=seed)
    gen = torch.Generator().manual_seed(seed)
    point = torch.rand(n, 2, generator=gen) * 1.8 - 0.9
    td = env.observe(point, torch.zeros(n, 1, dtype=torch.long))
    td["next_milestone"] = torch.bucketize(point[:, 0], torch.tensor([-0.3, 0.3]))
    return td


def test_learned_state_only_learns_labels():
    torch.manual_seed(0)
    train, test = toy_images(300, seed=0), toy_images(200, seed=1)
    p = LearnedTaskPredictor(K, cameras=(), state_dim=4, hidden=(64, 64), dropout=0.1)
    hist = p.fit(train, steps=300, batch_size=64, lr=3e-3)
    assert hist["loss"][-1] < hist["loss"][0]
    assert p.accuracy(test) > 0.9
    assert p(test).shape == (200,) and p(test).dtype == torch.long


def test_learned_pixels_learns_labels():
    torch.manual_seed(0)
    train, test = toy_images(300, seed=0), toy_images(100, seed=1)
    p = LearnedTaskPredictor(K, cameras=("cam0", "cam1"), image_size=16, hidden=(64,), dropout=0.1)
    # no random shift: a 4-pixel shift of a 16-pixel image moves points across label bands
    p.fit(train, steps=150, batch_size=64, lr=1e-3, augment=False)
    assert p.accuracy(test) > 0.9
    # predictions ignore the state (not configured) and follow the image
    shuffled = test.clone()
    shuffled["state"] = shuffled["state"][torch.randperm(100)]
    assert torch.equal(p(shuffled), p(test))


def test_default_architecture_is_the_papers():
    p = LearnedTaskPredictor(K, image_size=84, state_dim=29)
    linears = [m for m in p.head if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [512, 512, 512, K]
    assert linears[0].in_features == 32 * 35 * 35 + 29
    drops = [m.p for m in p.head if isinstance(m, torch.nn.Dropout)]
    assert drops == [0.5, 0.5, 0.5]
    convs = [m for m in p.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride[0] for c in convs] == [2, 1, 1, 1]


def test_save_load_sample_and_dropout_off_at_inference(tmp_path):
    torch.manual_seed(0)
    data = toy_images(64, seed=0)
    p = LearnedTaskPredictor(K, cameras=("cam0",), image_size=16, state_dim=4, hidden=(32,))
    p.fit(data, steps=10, batch_size=32)
    p.train()  # inference must not depend on the module's mode
    probs = p.probs(data)
    torch.testing.assert_close(p.probs(data), probs)
    assert p.training
    path = p.save(tmp_path / "run" / "task_predictor.pt")
    q = LearnedTaskPredictor.load(path)
    assert q.config == p.config
    torch.testing.assert_close(q.probs(data), probs)
    q.sample = True
    draws = torch.stack([q(data) for _ in range(20)])
    assert ((draws >= 0) & (draws < K)).all()
    assert (draws != draws[0]).any()  # not the argmax every time (untrained, spread p)


def make_set(root, n=40):
    graph = MilestoneGraph(
        (Milestone("left", "middle"), Milestone("middle", "right", 50), Milestone("right", "left"))
    )
    td = toy_images(3 * n, seed=4)
    examples = {}
    # examples of milestone z show x in band z; labelled with their next milestone
    for z, name in enumerate(graph.names):
        sel = td[td["next_milestone"] == z][:n]
        examples[name] = {"cam0": sel["cam0"], "cam1": sel["cam1"], "state": sel["state"]}
    extra = td[td["next_milestone"] == 0][:5]
    labelled = [("left", {"cam0": extra["cam0"], "cam1": extra["cam1"], "state": extra["state"]})]
    return load_milestone_set(write_milestone_set(root / "set", graph, examples, labelled))


def test_factory_trains_on_milestone_set_saves_and_reloads(tmp_path, monkeypatch):
    ms = make_set(tmp_path)
    path = tmp_path / "run" / "predictor.pt"
    p = make_task_predictor(
        "learned",
        milestone_set=ms,
        path=path,
        hidden=(32,),
        dropout=0.1,
        fit_kwargs={"steps": 100, "batch_size": 32, "lr": 1e-3, "augment": False},
    )
    assert isinstance(p, LearnedTaskPredictor) and path.is_file()
    assert p.config["cameras"] == ("cam0", "cam1") and p.config["state_dim"] == 4
    data = ms.predictor_data()
    assert p.accuracy(data) > 0.8
    # a second run loads instead of training
    monkeypatch.setattr(LearnedTaskPredictor, "fit", lambda *a, **k: pytest.fail("retrained"))
    q = make_task_predictor("learned", milestone_set=ms, path=path)
    torch.testing.assert_close(q.probs(data), p.probs(data))
    assert isinstance(make_task_predictor("naive", milestone_set=ms), NaiveTaskPredictor)
    assert make_task_predictor("oracle", num_milestones=3).num_milestones == 3
    with pytest.raises(ValueError):
        make_task_predictor("psychic", num_milestones=3)
    # the learned predictor drives TaskSwitch with the set's horizons
    env = TransformedEnv(ToyPixelEnv(seed=0), TaskSwitch.from_graph(q, ms.graph))
    td = env.rollout(10, break_when_any_done=False)
    z0 = td["milestone"][0].item()
    assert td["milestone"][: ms.graph.horizons[z0]].unique().tolist() == [z0]


def test_state_indices_select_the_entries_read_and_survive_save_load(tmp_path):
    torch.manual_seed(0)
    train, test = toy_images(300, seed=0), toy_images(200, seed=1)
    p = LearnedTaskPredictor(K, cameras=(), state_dim=4, state_indices=[0], hidden=(64,))
    p.fit(train, steps=300, batch_size=64, lr=3e-3)
    assert p.accuracy(test) > 0.9  # the labels depend on entry 0 only
    moved = test.clone()
    moved["state"][:, 1:] += 5.0  # entries the predictor does not read
    torch.testing.assert_close(p.probs(moved), p.probs(test))
    q = LearnedTaskPredictor.load(p.save(tmp_path / "p.pt"))
    assert q.state_indices == (0,)
    torch.testing.assert_close(q.probs(test), p.probs(test))
