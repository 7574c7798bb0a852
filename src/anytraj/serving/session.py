"""One connection's episode of a shared policy: the network once in memory, the episode state per client.

A policy keeps its episode state (ATM: the frame history of encodings, the instruction embedding,
the last predicted tracks) in its own instance attributes, and `reset`/`select_action` work on
those. `episode_copy` makes a second policy object that shares everything else with the loaded
one: the parameters, buffers and submodules (nn.Module's own fields), `config` and `runtime`
(normalization, the text encoder, ATM's track transformer); every other attribute is deep-copied
from the loaded policy, which the server never acts with, so it stays as it was after loading.
A connection's memory is then its history window, a few KB for ATM, not a copy of the weights.
"""

from __future__ import annotations

import copy

import numpy as np
from torch import nn

from anytraj.policies.base import Policy

_MODULE_FIELDS = frozenset(vars(nn.Module()))  # parameters, buffers, submodules, hooks, `training`
SHARED_FIELDS = frozenset({"config", "runtime"})


def episode_copy(policy: Policy) -> Policy:
    """A policy object with `policy`'s network and runtime, and episode state of its own."""
    clone = object.__new__(type(policy))
    for name, value in vars(policy).items():
        shared = name in _MODULE_FIELDS or name in SHARED_FIELDS
        clone.__dict__[name] = value if shared else copy.deepcopy(value)
    return clone


class PolicySession:
    """The episode of one connection: `reset(instruction)`, then `act(obs)` once per step."""

    def __init__(self, policy: Policy) -> None:
        self.policy = episode_copy(policy)
        self.instruction: str | None = None
        self.episode = 0  # episodes started on this connection
        self.step = 0  # steps acted in the current episode

    def reset(self, instruction: str) -> None:
        self.policy.reset(instruction)
        self.instruction = instruction
        self.episode += 1
        self.step = 0

    def follow(self, prompt: str | None, new_episode: bool) -> None:
        """openpi's episodes: a new one on the connection's first observation, on a changed prompt
        and on the observation's reset flag; otherwise the episode goes on (a first observation
        without a prompt is the server's to refuse)."""
        if self.instruction is None or new_episode or (prompt is not None and prompt != self.instruction):
            self.reset(prompt if prompt is not None else self.instruction)

    def act(self, obs: dict[str, np.ndarray], extras: bool = False) -> tuple[np.ndarray, int, dict]:
        """(action (A,) float32, the step it was chosen at, the policy's extras if asked)."""
        action = np.asarray(self.policy.select_action(obs), dtype=np.float32)
        step, self.step = self.step, self.step + 1
        return action, step, (dict(self.policy.extras()) if extras else {})

    def act_chunk(self, obs: dict[str, np.ndarray], extras: bool = False) -> tuple[np.ndarray, int, dict]:
        """(actions (H, A) float32: the policy's chunk from this step on (`Policy.action_chunk`), which
        the client executes without sending the observations in between; its first step; extras)."""
        actions = np.asarray(self.policy.action_chunk(obs), dtype=np.float32)
        step, self.step = self.step, self.step + len(actions)
        return actions, step, (dict(self.policy.extras()) if extras else {})
