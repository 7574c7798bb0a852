"""Client of `anytraj serve`: a robot loop asks a served policy for actions over a websocket.

    from anytraj.client import PolicyClient

    with PolicyClient("127.0.0.1", 8000, api_key=None) as policy:  # the server's key, if it has one
        print(policy.metadata["observation"])   # the keys, shapes and dtypes the policy reads
        policy.reset("open the drawer")         # a new episode (clears the policy's frame history)
        while True:
            action = policy.infer(obs)["action"]  # obs: {"agentview_rgb": (H, W, 3) uint8, "joint_states": ...}

This module depends on numpy, msgpack and websockets only (no torch, no other part of anytraj),
so it installs on a robot computer as it is. It also holds the wire protocol, which the server
(`anytraj.serving`) imports from here.

Wire format (protocol version 1)
--------------------------------
Every message, both ways, is one binary websocket frame holding one msgpack map (strings as
msgpack str, bytes as msgpack bin). A numpy array travels as the map

    {b"__ndarray__": True, b"data": <bin: the array's bytes in C order>,
     b"dtype": <numpy dtype string, e.g. "|u1", "<f4">, b"shape": [d0, d1, ...]}

and a numpy scalar as {b"__npgeneric__": True, b"data": <the value>, b"dtype": "<f4"}: the
layout of openpi's `msgpack_numpy`, field names as msgpack bin, so openpi-client reads the
arrays of a reply; the same names as str are read too. Only bool, integer and floating dtypes
travel (never object arrays: decoding runs no code). Decoded arrays are writable copies; a map
whose data length does not match its dtype and shape is refused.

Messages
--------
server -> client, once, right after the connection opens:
    {"type": "metadata", "protocol": 1, "anytraj_version": "0.1.0", "policy": "atm",
     "checkpoint": "/abs/runs/atm/last", "action_dim": 4, "action_dtype": "float32",
     "views": ["agentview", "eye_in_hand"], "frame_history": 10,
     "observation": {"agentview_rgb": {"shape": [128, 128, 3], "dtype": "uint8"},
                     "joint_states": {"shape": [7], "dtype": "float32"}, ...},
     "proprio_keys": [...], "proprio_dim": 8, "tasks": {"reach": "reach the goal position", ...}, "env": {...}}
    (a `null` in a shape is a length the server could not learn; `proprio_dim` then bounds the sum)
client -> server:
    {"type": "reset", "instruction": "open the drawer"}        -> {"type": "reset", "episode": 1,
                                                                    "instruction": "open the drawer"}
    {"type": "infer", "obs": {key: array, ...}, "extras": false} -> {"type": "action", "action": (A,) float32,
                                                                    "episode": 1, "step": 0,
                                                                    "timing": {"infer_ms": 3.2, "server_ms": 3.9},
                                                                    "extras": {...} (only if asked)}
    {"type": "metadata"}                                         -> the metadata message again
"infer_ms" is the policy alone; "server_ms" counts from the request's arrival (decoding, checking
and waiting for the inference thread included). "extras" holds what the policy shows besides the
action, e.g. ATM's predicted tracks {"tracks": (V, 32, 16, 2) float32}. Any request may carry an
"id" (any msgpack value); its reply carries the same "id".

A request the server cannot act on is answered, and the connection stays open:
    {"type": "error", "error": "malformed" | "request" | "observation" | "state" | "internal",
     "message": "...", "key": <the observation key at fault or null>,
     "expected": {"shape": [...], "dtype": "..."} or null, "got": {...} or null}
Replies come in request order, one per request. A frame larger than MAX_MESSAGE_BYTES (64 MiB)
closes the connection (websocket close code 1009) instead. Each connection is its own episode:
`reset` starts one (an `infer` before the first `reset` is an error of kind "state"). Observation
keys the policy does not read are ignored.

openpi's dialect (what openpi-client's `WebsocketClientPolicy` sends)
--------------------------------------------------------------------
A map without a "type" is one observation, the keys of the metadata's "observation" plus:
    "prompt": the instruction (needed on the connection's first observation)
    "reset": true on the first observation of an episode that keeps the prompt (optional)
    "extras": true to get the policy's extras (optional)
An episode starts on the connection's first observation, when "prompt" differs from the
episode's instruction, and when "reset" is true. openpi-client's `reset()` sends nothing (it only
drops the `ActionChunkBroker`'s chunk), so a robot loop that repeats a task with the same prompt
sets `obs["reset"] = True` on the next episode's first observation. The reply:
    {"type": "action", "actions": (H, A) float32, "episode": 1, "step": 0, "timing": {...}
     [, "extras": {name: (H, ...)}]}
Every array in it has the chunk along its first axis, as openpi's `ActionChunkBroker` slices
them: H = 1 for a policy that decides every step (ATM, BC, ...), Diffusion Policy's executed
chunk (`action_steps`) otherwise; "step" is the chunk's first step. Run such a policy with
`ActionChunkBroker(policy, action_horizon=H)`. An error goes back as a text frame holding the
error map as JSON, which openpi-client raises as a RuntimeError; the connection stays open.

Who may connect
---------------
A server started with an API key (`anytraj serve --api-key`, or ANYTRAJ_API_KEY) refuses the
websocket handshake with HTTP 401 unless it carries the header `Authorization: Api-Key <key>`:
what `PolicyClient(api_key=...)` and openpi-client's `WebsocketClientPolicy(api_key=...)` send.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import msgpack
import numpy as np
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 2**20  # the largest frame either side accepts (a wrong-sized image still gets a reply)
_DTYPE_KINDS = "biuf"  # bool, signed and unsigned integers, floats


class CodecError(ValueError):
    """A msgpack message that is not a valid anytraj message (or an array the codec cannot carry)."""


def _encode(obj: Any) -> Any:
    """msgpack's `default` hook: numpy arrays and scalars to their maps."""
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _DTYPE_KINDS:
        raise CodecError(f"numpy dtype {obj.dtype} does not travel (only bool, integer and float arrays)")
    # byte-string field names, as openpi's msgpack_numpy writes them (and, unlike str ones, reads them back)
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} in an anytraj message")


def _field(obj: dict, name: str) -> Any:
    """obj[name], under a str key or openpi's bytes key."""
    return obj[name] if name in obj else obj[name.encode()]


def _dtype(text: Any) -> np.dtype:
    if isinstance(text, bytes):
        text = text.decode()
    if not isinstance(text, str):
        raise CodecError(f"an array's dtype must be a numpy dtype string such as '<f4', got {text!r}")
    try:
        dtype = np.dtype(text)
    except TypeError as e:
        raise CodecError(f"unknown numpy dtype {text!r}") from e
    if dtype.kind not in _DTYPE_KINDS:
        raise CodecError(f"dtype {text!r} does not travel (only bool, integer and float arrays)")
    return dtype


def _decode(obj: dict) -> Any:
    """msgpack's `object_hook`: array and scalar maps back to numpy."""
    try:
        if "__ndarray__" in obj or b"__ndarray__" in obj:
            data, dtype, shape = _field(obj, "data"), _dtype(_field(obj, "dtype")), _field(obj, "shape")
            if not isinstance(data, bytes) or not isinstance(shape, list | tuple):
                raise CodecError("an ndarray map needs bin 'data' and a list 'shape'")
            if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
                raise CodecError(f"ndarray shape {shape!r} is not a list of non-negative integers")
            if len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
                raise CodecError(f"ndarray of shape {list(shape)} and dtype {dtype.str} cannot hold {len(data)} bytes")
            return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
        if "__npgeneric__" in obj or b"__npgeneric__" in obj:
            return _dtype(_field(obj, "dtype")).type(_field(obj, "data"))
    except KeyError as e:
        raise CodecError(f"an array map lacks the field {e.args[0]!r}") from e
    except (TypeError, ValueError, OverflowError) as e:
        if isinstance(e, CodecError):
            raise
        raise CodecError(f"malformed array map: {e}") from e
    return obj


def pack(message: Any) -> bytes:
    """One message (maps, lists, str, numbers, numpy arrays) to msgpack bytes."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """msgpack bytes back to the message; raises CodecError when they are not a valid one."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError(f"expected a binary frame of msgpack, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except CodecError:
        raise
    except (msgpack.exceptions.ExtraData, msgpack.exceptions.UnpackException, ValueError, TypeError) as e:
        raise CodecError(f"not a msgpack message ({type(e).__name__}{': ' + str(e) if str(e) else ''})") from e


class _RedactAuthorization(logging.Filter):
    """Hides the value of an Authorization header that websockets logs at DEBUG ("< Authorization: ...")."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) == 2 and str(args[0]).lower() == "authorization":
            record.args = (args[0], "<redacted>")
        return True


def websockets_logger(side: str) -> logging.Logger:
    """The logger a websocket connection logs through ("client" or "server"): websockets' own, under
    anytraj, with the API key redacted from the handshake headers it logs at DEBUG."""
    logger = logging.getLogger(f"anytraj.websockets.{side}")
    if not any(isinstance(f, _RedactAuthorization) for f in logger.filters):
        logger.addFilter(_RedactAuthorization())
    return logger


class PolicyServerError(RuntimeError):
    """The server's error reply to a request, with its fields as attributes."""

    def __init__(self, reply: dict[str, Any]) -> None:
        self.reply = reply
        self.kind: str = reply.get("error", "unknown")
        self.key: str | None = reply.get("key")
        self.expected: dict | None = reply.get("expected")
        self.got: dict | None = reply.get("got")
        super().__init__(f"{self.kind}: {reply.get('message', '')}")


class PolicyClient:
    """A blocking connection to one served policy: one episode state on the server per client.

    Safe to share between threads (one request at a time); `timeout` bounds each reply, in seconds."""

    def __init__(
        self, host: str = "127.0.0.1", port: int = 8000, *, timeout: float | None = 30.0, api_key: str | None = None
    ) -> None:
        self.url = f"ws://{host}:{port}"
        self.timeout = timeout
        self._lock = threading.Lock()
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        # no compression (images do not shrink, deflate costs time); no proxy from the environment
        try:
            self._ws = connect(
                self.url,
                compression=None,
                max_size=MAX_MESSAGE_BYTES,
                proxy=None,
                open_timeout=timeout,
                additional_headers=headers,
                logger=websockets_logger("client"),
                legacy=True,
            )
        except InvalidStatus as e:
            if e.response.status_code == 401:
                raise PermissionError(
                    f"{self.url} refused the connection: "
                    f"{'wrong API key' if api_key else 'it needs an API key (api_key=...)'}"
                ) from None
            raise
        try:
            self.metadata: dict[str, Any] = unpack(self._ws.recv(timeout))
            if not isinstance(self.metadata, dict) or self.metadata.get("type") != "metadata":
                raise CodecError(f"{self.url} did not open with a metadata message: is it `anytraj serve`?")
            if self.metadata.get("protocol") != PROTOCOL_VERSION:
                raise CodecError(
                    f"{self.url} speaks protocol {self.metadata.get('protocol')!r}, "
                    f"this client {PROTOCOL_VERSION}: use the same anytraj version on both sides"
                )
        except BaseException:
            self._ws.close()
            raise

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request, return its reply; an error reply raises PolicyServerError."""
        with self._lock:
            self._ws.send(pack(message))
            reply = unpack(self._ws.recv(self.timeout))
        if not isinstance(reply, dict):
            raise CodecError(f"{self.url} answered with a {type(reply).__name__}, not a map")
        if reply.get("type") == "error":
            raise PolicyServerError(reply)
        return reply

    def reset(self, instruction: str) -> dict[str, Any]:
        """Start a new episode on the server (clears this connection's history) for `instruction`."""
        return self.request({"type": "reset", "instruction": instruction})

    def infer(self, obs: dict[str, Any], *, extras: bool = False) -> dict[str, Any]:
        """One observation -> the reply: {"action": (A,) float32, "episode", "step", "timing"[, "extras"]}."""
        return self.request({"type": "infer", "obs": obs, "extras": bool(extras)})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
