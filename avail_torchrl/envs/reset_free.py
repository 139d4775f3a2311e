"""``ResetFree``: make any gymnasium environment reset-free.

AVAIL (Xu, Hu et al.) practises without episodic resets: time is segmented by the task
switcher, and a collector's ``reset()`` at a segment end must not move the world
(``docs/conventions.md``, "Reset-free").
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["ResetFree"]


class ResetFree(gym.Wrapper):
    """A wrapper whose ``reset()`` after the first returns the current observation.

    Only the first ``reset()`` (and one after a true terminal state, when
    ``reset_on_terminal``) resets the wrapped environment; ``info["resets"]`` counts these
    true resets (the first included), so ``resets - 1`` is the number of interventions.
    ``truncated`` from the wrapped env (e.g. gymnasium's ``TimeLimit``) is masked by
    default: in a reset-free run the task switcher, not the env, ends segments.

    Args:
        env: the environment to wrap.
        mask_truncation: return ``truncated=False`` whatever the wrapped env says.
        reset_on_terminal: after ``terminated=True`` (a state the env cannot continue from)
            the next ``reset()`` is a true reset; if False it also returns the current
            observation.

    Example:
        >>> import gymnasium as gym
        >>> env = ResetFree(gym.make("Pendulum-v1"))
        >>> obs0, info = env.reset(seed=0)
        >>> obs1, *_ = env.step(env.action_space.sample())
        >>> obs2, info = env.reset()
        >>> bool((obs1 == obs2).all()), info["resets"]
        (True, 1)
    """

    def __init__(
        self, env: gym.Env, mask_truncation: bool = True, reset_on_terminal: bool = True
    ) -> None:
        super().__init__(env)
        self.mask_truncation = mask_truncation
        self.reset_on_terminal = reset_on_terminal
        self._last: tuple[Any, dict[str, Any]] | None = None
        self._terminal = False
        self._resets = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """A true reset the first time (or after a terminal state); else the current obs.

        ``options={"hard": True}`` forces a true reset.
        """
        hard = bool(options and options.get("hard", False))
        if self._last is None or hard or (self._terminal and self.reset_on_terminal):
            obs, info = self.env.reset(seed=seed, options=options)
            self._resets += 1
            self._terminal = False
        else:
            obs, info = self._last
            info = dict(info)
        info["resets"] = self._resets
        self._last = (obs, info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self._last is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["resets"] = self._resets
        self._terminal = bool(terminated)
        self._last = (obs, info)
        if self.mask_truncation:
            truncated = False
        return obs, reward, terminated, truncated, info
