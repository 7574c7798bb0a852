"""The requests `anytraj serve` understands and the replies it sends, in both of its dialects.

One decoded frame (msgpack, the codec of `anytraj.client`) becomes one `Request`:
- anytraj's own: a map whose "type" is "infer", "reset" or "metadata" (see anytraj.client);
- openpi's: any map without a "type", read as one bare observation, as openpi-client's
  `WebsocketClientPolicy.infer(obs)` sends it. "prompt" carries the instruction; an episode
  starts on the connection's first observation, when the prompt changes, and when the
  observation holds `"reset": True` (openpi's `reset()` sends nothing, so the robot loop sets
  that flag on the first observation of every episode that keeps the prompt).

The reply to an openpi observation is {"actions": (H, A) float32, "type": "action", "episode",
"step", "timing"}: every array in it has the chunk along its first axis, because openpi's
`ActionChunkBroker` slices every array of a reply that way (H = 1 for a policy that decides every
step; Diffusion Policy's executed chunk otherwise). Its errors go back as a text frame (JSON of
the error map), which openpi-client raises as a RuntimeError instead of returning it as actions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from anytraj.client import pack

REQUEST_TYPES = ("infer", "reset", "metadata")
OPENPI_PROMPT = "prompt"  # openpi's instruction key
OPENPI_RESET = "reset"  # True: this observation starts a new episode (even with the same prompt)
OPENPI_EXTRAS = "extras"  # True: add the policy's extras, each with a leading chunk axis


class RequestError(ValueError):
    """A request answered with an error reply of `kind` (see the protocol in anytraj.client)."""

    def __init__(self, kind: str, message: str, key: str | None = None, expected: Any = None, got: Any = None):
        super().__init__(message)
        self.kind, self.key, self.expected, self.got = kind, key, expected, got

    def reply(self) -> dict[str, Any]:
        return {
            "type": "error",
            "error": self.kind,
            "message": str(self),
            "key": self.key,
            "expected": self.expected,
            "got": self.got,
        }


@dataclass(frozen=True)
class Request:
    """One request, whichever dialect it came in."""

    kind: str  # "infer" | "reset" | "metadata"
    openpi: bool = False
    obs: Any = None
    instruction: str | None = None  # reset: the instruction; openpi: the prompt, when sent
    new_episode: bool = False  # openpi: the observation's reset flag
    extras: bool = False


def is_openpi(message: Any) -> bool:
    """Whether a decoded frame is in openpi's dialect: a map without a "type", the observation itself."""
    return isinstance(message, dict) and "type" not in message


def parse(message: Any) -> Request:
    """A decoded frame -> its Request; raises RequestError for a frame that is neither dialect."""
    if not isinstance(message, dict):
        raise RequestError(
            "request",
            "a request is a msgpack map with a 'type': 'infer', 'reset' or 'metadata', "
            f"or a bare observation map as openpi sends it; got a {type(message).__name__}",
        )
    if is_openpi(message):
        prompt = message.get(OPENPI_PROMPT)
        if prompt is not None and (not isinstance(prompt, str) or not prompt.strip()):
            raise RequestError("request", f"{OPENPI_PROMPT!r} must be the instruction as a non-empty string")
        flag = message.get(OPENPI_RESET, False)
        return Request(
            "infer",
            openpi=True,
            obs=message,
            instruction=prompt,
            new_episode=_flag(flag, OPENPI_RESET),
            extras=_flag(message.get(OPENPI_EXTRAS, False), OPENPI_EXTRAS),
        )
    kind = message["type"]
    if kind not in REQUEST_TYPES:
        raise RequestError(
            "request",
            f"unknown request type {kind!r}; expected 'infer', 'reset' or 'metadata' "
            "(or, as openpi sends it, a bare observation map without a 'type')",
        )
    if kind == "reset":
        instruction = message.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise RequestError("request", "'reset' needs an 'instruction': the task as a non-empty string")
        return Request("reset", instruction=instruction)
    return Request(kind, obs=message.get("obs"), extras=bool(message.get("extras")))


def _flag(value: Any, key: str) -> bool:
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise RequestError("request", f"{key!r} must be true or false, got {value!r}")


def action_reply(
    request: Request,
    actions: np.ndarray,
    episode: int,
    step: int,
    timing: dict[str, float],
    extras: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """The reply to an infer: `actions` (H, A) float32, chosen from step `step` of the episode on.
    anytraj's dialect acts one step at a time (H = 1): its reply holds the (A,) "action"."""
    reply: dict[str, Any] = {"type": "action", "episode": episode, "step": step, "timing": timing}
    if request.openpi:
        reply["actions"] = actions
        if request.extras:  # the chunk axis first, as openpi's broker slices (the chunk's first step)
            reply["extras"] = {
                k: np.repeat(np.asarray(v)[None], len(actions), axis=0) for k, v in (extras or {}).items()
            }
    else:
        reply["action"] = actions[0]
        if request.extras:
            reply["extras"] = extras or {}
    return reply


def encode(reply: dict[str, Any], message: Any) -> bytes | str:
    """The frame that answers the decoded frame `message` (None: undecodable) with `reply`: msgpack
    bytes, echoing an anytraj request's "id"; an openpi observation's error as a text frame."""
    if is_openpi(message):
        return json.dumps(reply) if reply["type"] == "error" else pack(reply)
    if isinstance(message, dict) and "id" in message:
        reply = {**reply, "id": message["id"]}
    return pack(reply)
