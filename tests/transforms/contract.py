"""TorchRL's transform contract as reusable checks.

TorchRL's own transform tests (pytorch/rl ``test/transforms/_transforms_common.py``,
class ``TransformBase``) name what a reusable transform must do; the same list is in
/work/shared/NOTES.md. Each check below is a plain function taking *factories* (callables
with no arguments), so that a worker process can build its own copy of the transform:

==============================  =====================================================
check                           what it builds
==============================  =====================================================
:func:`check_single_env`        ``TransformedEnv(env, t)``: ``check_env_specs`` + rollout
:func:`check_serial_env`        ``SerialEnv(n, lambda: TransformedEnv(env, t))``
:func:`check_parallel_env`      ``ParallelEnv(n, lambda: TransformedEnv(env, t))``
:func:`check_trans_serial_env`  ``TransformedEnv(SerialEnv(n, env), t)``
:func:`check_trans_parallel_env` ``TransformedEnv(ParallelEnv(n, env), t)``
:func:`check_no_env`            ``t(tensordict)`` with no parent
:func:`check_compose`           ``Compose(t)`` offline and in an env
:func:`check_model`             ``nn.Sequential(t, nn.Identity())(tensordict)``
:func:`check_rb`                ``ReplayBuffer.append_transform(t)``: sample, ``rb[:]``,
                                raw storage untouched
:func:`check_rb_clone_of_env`   the env's instance appended as ``t.clone()`` (a transform
                                has one parent; NOTES), and ``append_transform`` calling
                                ``eval()``
==============================  =====================================================

The optional ``check`` callbacks receive the output tensordict and assert what the
transform is for (e.g. that a reward was written); the contract itself only asserts
what every transform must satisfy.

:class:`TransformContract` bundles them as pytest test methods. Subclass it in a test
module and implement :meth:`TransformContract.make_transform`::

    from contract import TransformContract

    class TestMyTransform(TransformContract):
        inverse_skip_reason = "MyTransform has no inverse"

        def make_transform(self):
            return MyTransform()

        def check_transition(self, td):  # optional: offline / replay-buffer output
            assert ("next", "my_key") in td.keys(True)

Imports: ``tests/`` and ``tests/transforms/`` are on ``sys.path`` under pytest's default
``prepend`` import mode (no ``__init__.py`` in tests), so use ``from contract import ...``
and ``from toy_envs import ...``. Worker processes of ``ParallelEnv`` (spawn) inherit
``sys.path``, so factories defined in a test module can be unpickled there.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, Transform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from toy_envs import ToyPixelEnv, toy_transitions

__all__ = [
    "TransformContract",
    "check_compose",
    "check_model",
    "check_no_env",
    "check_parallel_env",
    "check_rb",
    "check_rb_clone_of_env",
    "check_serial_env",
    "check_single_env",
    "check_trans_parallel_env",
    "check_trans_serial_env",
    "transformed_env",
]

EnvFactory = Callable[[], EnvBase]
TransformFactory = Callable[[], Transform]
Check = Callable[[TensorDictBase], None] | None

ROLLOUT_STEPS = 4


def transformed_env(make_env: EnvFactory, make_transform: TransformFactory) -> TransformedEnv:
    """``TransformedEnv(make_env(), make_transform())``; picklable through ``functools.partial``.

    A base env that is already a ``TransformedEnv`` gets the transform appended.
    """
    env = make_env()
    if isinstance(env, TransformedEnv):
        return env.append_transform(make_transform())
    return TransformedEnv(env, make_transform())


def _rollout_and_check(env: EnvBase, check: Check) -> TensorDictBase:
    check_env_specs(env)
    td = env.rollout(ROLLOUT_STEPS, break_when_any_done=False)
    assert td.shape[-1] == ROLLOUT_STEPS
    # Every entry the specs promise must be there, with the spec's dtype and shape.
    for key, spec in env.full_reward_spec.items(True, True):
        value = td.get(("next", key))
        assert value.dtype == spec.dtype, (key, value.dtype, spec.dtype)
        assert (
            value.shape[-len(spec.shape) + len(env.batch_size) :]
            == spec.shape[len(env.batch_size) :]
        )
    if check is not None:
        check(td)
    return td


def check_single_env(make_env: EnvFactory, make_transform: TransformFactory, check: Check = None):
    """The transform in a single ``TransformedEnv``: specs match the data, rollout works."""
    env = transformed_env(make_env, make_transform)
    try:
        return _rollout_and_check(env, check)
    finally:
        env.close()


def check_serial_env(
    make_env: EnvFactory, make_transform: TransformFactory, check: Check = None, num_workers=2
):
    """``SerialEnv`` of transformed envs (each sub-env owns a transform)."""
    env = SerialEnv(num_workers, functools.partial(transformed_env, make_env, make_transform))
    try:
        return _rollout_and_check(env, check)
    finally:
        env.close()


def check_parallel_env(
    make_env: EnvFactory,
    make_transform: TransformFactory,
    check: Check = None,
    num_workers: int = 2,
    mp_start_method: str | None = None,
):
    """``ParallelEnv`` of transformed envs: the transform is pickled into worker processes."""
    env = ParallelEnv(
        num_workers,
        functools.partial(transformed_env, make_env, make_transform),
        mp_start_method=mp_start_method,
    )
    try:
        return _rollout_and_check(env, check)
    finally:
        env.close()


def check_trans_serial_env(
    make_env: EnvFactory, make_transform: TransformFactory, check: Check = None, num_workers=2
):
    """The transform on top of a ``SerialEnv``: it sees a batched tensordict."""
    env = TransformedEnv(SerialEnv(num_workers, make_env), make_transform())
    try:
        return _rollout_and_check(env, check)
    finally:
        env.close()


def check_trans_parallel_env(
    make_env: EnvFactory,
    make_transform: TransformFactory,
    check: Check = None,
    num_workers: int = 2,
    mp_start_method: str | None = None,
):
    """The transform on top of a ``ParallelEnv``."""
    env = TransformedEnv(
        ParallelEnv(num_workers, make_env, mp_start_method=mp_start_method), make_transform()
    )
    try:
        return _rollout_and_check(env, check)
    finally:
        env.close()


def check_no_env(make_transform: TransformFactory, data: TensorDictBase, check: Check = None):
    """The transform called on a tensordict, with no parent env."""
    t = make_transform()
    assert t.parent is None
    out = t(data.clone())
    assert isinstance(out, TensorDictBase)
    assert out.batch_size == data.batch_size
    if check is not None:
        check(out)
    return out


def check_compose(
    make_env: EnvFactory, make_transform: TransformFactory, data: TensorDictBase, check=None
):
    """``Compose(t)`` gives the same output as ``t`` offline, and works in an env."""
    t = make_transform()
    compose = Compose(t)
    out = compose(data.clone())
    if check is not None:
        check(out)
    # Same result as the bare transform (shares its modules, so outputs can be compared).
    torch.manual_seed(0)
    ref = t.clone()(data.clone())
    torch.manual_seed(0)
    out2 = compose(data.clone())
    for key in ref.keys(True, True):
        torch.testing.assert_close(out2.get(key), ref.get(key))
    env = transformed_env(make_env, lambda: Compose(make_transform()))
    try:
        _rollout_and_check(env, None)
    finally:
        env.close()
    return out


def check_model(make_transform: TransformFactory, data: TensorDictBase, check: Check = None):
    """The transform as a module inside ``nn.Sequential``."""
    model = nn.Sequential(make_transform(), nn.Identity())
    out = model(data.clone())
    if check is not None:
        check(out)
    return out


def check_rb(
    make_transform: TransformFactory,
    data: TensorDictBase,
    check: Check = None,
    batch_size: int = 4,
):
    """Appended to a replay buffer: applied at ``sample()`` and ``rb[:]``, never to storage."""
    rb = ReplayBuffer(storage=LazyTensorStorage(data.numel()), batch_size=batch_size)
    t = make_transform()
    rb.append_transform(t)
    rb.extend(data.clone())
    raw_before = rb.storage[:].clone()
    sample = rb.sample()
    assert sample.shape[0] == batch_size
    if check is not None:
        check(sample)
    everything = rb[:]
    if check is not None:
        check(everything)
    raw_after = rb.storage[:]
    for key in raw_before.keys(True, True):
        torch.testing.assert_close(raw_after.get(key), raw_before.get(key))
    return sample


def check_rb_clone_of_env(
    make_env: EnvFactory,
    make_transform: TransformFactory,
    data: TensorDictBase,
    check: Check = None,
):
    """The env's transform instance reused in a buffer as ``t.clone()``.

    A transform has one parent, so appending the env's own instance raises; ``clone()``
    shares the modules. ``append_transform`` calls ``eval()`` on what it receives: the
    env's transform keeps working after that.
    """
    t = make_transform()
    env = transformed_env(make_env, lambda: t)
    try:
        rb = ReplayBuffer(storage=LazyTensorStorage(data.numel()), batch_size=4)
        t_rb = t.clone()
        assert t_rb.parent is None
        rb.append_transform(t_rb)
        rb.extend(data.clone())
        sample = rb.sample()
        if check is not None:
            check(sample)
        _rollout_and_check(env, None)
    finally:
        env.close()
    return sample


class TransformContract:
    """pytest test methods for TorchRL's transform contract; subclass as ``Test...``.

    Override:
        make_transform: a fresh transform (required).
        make_env: the base env (default: :class:`toy_envs.ToyPixelEnv`).
        make_data: transitions for offline / replay-buffer checks (default:
            :func:`toy_transitions` of 8 rows, with a ``milestone`` over
            ``num_milestones``).
        check_rollout: assertions on an env rollout (default: none).
        check_transition: assertions on offline / replay-buffer output (default: none).
        inverse_skip_reason: ``None`` if :meth:`test_transform_inverse` is implemented by
            the subclass, else the reason it is skipped.
        mp_start_method: for the ParallelEnv checks (``None``: TorchRL's default, spawn).
    """

    num_milestones: int = 1
    num_workers: int = 2
    mp_start_method: str | None = None
    inverse_skip_reason: str | None = "this transform has no inverse"

    # -- hooks -------------------------------------------------------------------------
    def make_transform(self) -> Transform:
        raise NotImplementedError

    def make_env(self) -> EnvBase:
        return ToyPixelEnv(seed=0)

    def make_data(self) -> TensorDictBase:
        return toy_transitions(8, num_milestones=self.num_milestones)

    def check_rollout(self, td: TensorDictBase) -> None:
        return None

    def check_transition(self, td: TensorDictBase) -> None:
        return None

    # -- the contract ------------------------------------------------------------------
    def test_single_trans_env_check(self):
        check_single_env(self.make_env, self.make_transform, self.check_rollout)

    def test_serial_trans_env_check(self):
        check_serial_env(self.make_env, self.make_transform, self.check_rollout, self.num_workers)

    def test_parallel_trans_env_check(self):
        check_parallel_env(
            self.make_env,
            self.make_transform,
            self.check_rollout,
            self.num_workers,
            self.mp_start_method,
        )

    def test_trans_serial_env_check(self):
        check_trans_serial_env(
            self.make_env, self.make_transform, self.check_rollout, self.num_workers
        )

    def test_trans_parallel_env_check(self):
        check_trans_parallel_env(
            self.make_env,
            self.make_transform,
            self.check_rollout,
            self.num_workers,
            self.mp_start_method,
        )

    def test_transform_no_env(self):
        check_no_env(self.make_transform, self.make_data(), self.check_transition)

    def test_transform_compose(self):
        check_compose(self.make_env, self.make_transform, self.make_data(), self.check_transition)

    def test_transform_model(self):
        check_model(self.make_transform, self.make_data(), self.check_transition)

    def test_transform_rb(self):
        check_rb(self.make_transform, self.make_data(), self.check_transition)

    def test_transform_rb_clone_of_env(self):
        check_rb_clone_of_env(
            self.make_env, self.make_transform, self.make_data(), self.check_transition
        )

    def test_transform_inverse(self):
        if self.inverse_skip_reason is not None:
            pytest.skip(self.inverse_skip_reason)
        raise NotImplementedError("override test_transform_inverse or set inverse_skip_reason")
