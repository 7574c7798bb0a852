"""A websocket policy server for real robots (`anytraj serve`), for anytraj's client and openpi's.

    policy = load_policy("runs/atm/last")
    PolicyServer(policy, host="0.0.0.0", port=8000).serve_forever()   # blocks; Ctrl-C stops it
    with serve_in_thread(policy, port=0) as server:                     # in the background (tests,
        PolicyClient("127.0.0.1", server.port)                          # notebooks); a free port

The wire protocol (msgpack maps, the numpy codec, every message and reply) is documented in
`anytraj.client`, which robot code imports without torch; `serving.protocol` reads requests in
either dialect (anytraj's typed requests, openpi's bare observations) and shapes the replies. On
connect the server sends the metadata (policy, action width, the observation keys with shapes
and dtypes, views, versions); then it answers each request with one reply, in order.

Who may connect: with an `api_key`, the websocket handshake must carry the header
`Authorization: Api-Key <key>` (what openpi-client sends for its `api_key`); any other is refused
with HTTP 401 before a connection, a session or any model work exists. The key is compared in
constant time and never logged.

Concurrency: an asyncio server, one handler per connection; each connection acts on its own
`PolicySession` (its own episode state over the one shared network, see session.py). Inference
runs on one worker thread, one request at a time (torch already spreads one request over the
cores it is given), so the event loop keeps receiving, decoding and checking other clients'
requests meanwhile and a reply is always computed from its own connection's state. A request the
server cannot act on (not msgpack, not a map, an unknown type, an observation with a missing,
wrong-dtype or wrong-shaped key, an `infer` before `reset`) is answered with an error reply naming
what was wrong, and the connection and the server go on. `GET /healthz` answers 200 for probes
(without a key: it tells nothing about the policy).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import http
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from websockets.asyncio.server import Request as HTTPRequest
from websockets.asyncio.server import Response, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

import anytraj
from anytraj.client import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, CodecError, pack, unpack, websockets_logger
from anytraj.policies.base import Policy
from anytraj.serving.observation import ObservationError, ObservationSpec
from anytraj.serving.protocol import Request, RequestError, action_reply, encode, parse
from anytraj.serving.session import PolicySession

logger = logging.getLogger("anytraj.serving")


def policy_metadata(policy: Policy, spec: ObservationSpec) -> dict[str, Any]:
    """The metadata message: what a client needs to know before sending its first observation."""
    meta = policy.meta
    config = getattr(policy, "config", None)
    frame_history = type(policy).needs(config).frame_history if config is not None else None
    trained = meta.get("dataset", {}).get("tasks", []) if isinstance(meta.get("dataset"), dict) else []
    return {
        "type": "metadata",
        "protocol": PROTOCOL_VERSION,
        "anytraj_version": anytraj.__version__,
        "policy": policy.policy_type,
        "checkpoint": str(policy.path),
        "action_dim": int(policy.action_norm.mean.size),
        "action_dtype": "float32",
        "views": list(policy.views),
        "frame_history": frame_history,
        "observation": spec.to_dict(),
        "proprio_keys": list(spec.proprio_keys),
        "proprio_dim": spec.proprio_dim,
        "tasks": _instructions(meta.get("env", {}), list(trained)),
        "env": meta.get("env", {}),
    }


def _instructions(env_args: dict[str, Any], tasks: list[str]) -> dict[str, str | None]:
    """Each trained task's instruction, as the env registry words it (None for an unknown env)."""
    from anytraj.envs import env_name_of, env_spec

    try:
        known = env_spec(env_name_of(env_args)).instructions
    except ValueError:
        known = {}
    return {task: known.get(task) for task in tasks}


class PolicyServer:
    """Serves one loaded policy to any number of clients; see the module docstring."""

    def __init__(
        self,
        policy: Policy,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
        api_key: str | None = None,
    ) -> None:
        self.policy = policy  # the template every connection copies its episode state from; never acts
        self.host, self.port, self.max_message_bytes = host, port, max_message_bytes
        if api_key is not None and not api_key.strip():
            raise ValueError("api_key must be a non-empty string (or None: anyone who reaches the port may connect)")
        # the digest of the header a client must send: compared in constant time, whatever its length
        self._authorization = None if api_key is None else _digest(f"Api-Key {api_key}")
        self.stats = {"connections": 0, "requests": 0, "errors": 0, "refused": 0}
        self.spec = ObservationSpec.of_policy(policy)
        self.metadata = policy_metadata(policy, self.spec)
        self._executor: ThreadPoolExecutor | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    async def serve(
        self, started: Callable[[PolicyServer], None] | None = None, stop: asyncio.Event | None = None
    ) -> None:
        """Serve until `stop` is set (or forever); `started(self)` runs once the port is bound
        (`self.port` is then the real one, also when 0 asked for a free port)."""
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="anytraj-infer")
        try:
            async with serve(
                self._handle,
                self.host,
                self.port,
                compression=None,
                max_size=self.max_message_bytes,
                process_request=self._process_request,
                logger=websockets_logger("server"),
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                if started is not None:
                    started(self)
                if stop is None:
                    await server.serve_forever()
                else:
                    await stop.wait()
        finally:
            self._executor.shutdown(wait=True)
            logger.info(
                "stopped after %(connections)d connections (%(refused)d refused), %(requests)d requests, "
                "%(errors)d errors",
                self.stats,
            )

    def serve_forever(self, started: Callable[[PolicyServer], None] | None = None) -> None:
        """Block serving; Ctrl-C closes every connection, waits for the inference in flight and
        raises KeyboardInterrupt."""
        asyncio.run(self.serve(started))

    # -- one connection ----------------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        self.stats["connections"] += 1
        peer = ws.remote_address
        logger.info("connection from %s", peer)
        session = PolicySession(self.policy)
        try:
            await ws.send(pack(self.metadata))
            async for raw in ws:
                await ws.send(await self._answer(session, raw))
        except ConnectionClosed:
            pass
        finally:
            logger.info("connection from %s closed after %d episodes", peer, session.episode)

    async def _answer(self, session: PolicySession, raw: bytes | str) -> bytes | str:
        self.stats["requests"] += 1
        received = time.perf_counter()
        message: Any = None
        try:
            if isinstance(raw, str):
                raise RequestError("malformed", "send binary frames of msgpack, not text frames")
            try:
                message = unpack(raw)
            except CodecError as e:
                raise RequestError("malformed", str(e)) from e
            reply = await self._dispatch(session, parse(message), received)
        except RequestError as e:
            reply = e.reply()
        except Exception as e:  # the policy itself failed: say so, keep serving
            logger.exception("request failed")
            reply = RequestError("internal", f"{type(e).__name__}: {e}").reply()
        if reply["type"] == "error":
            self.stats["errors"] += 1
        return encode(reply, message)

    async def _dispatch(self, session: PolicySession, request: Request, received: float) -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        if request.kind == "metadata":
            return self.metadata
        if request.kind == "reset":
            await loop.run_in_executor(self._executor, session.reset, request.instruction)
            return {"type": "reset", "episode": session.episode, "instruction": request.instruction}
        if request.openpi and request.instruction is None and session.instruction is None:
            raise RequestError(
                "state", "no episode yet: the first observation of a connection needs a 'prompt' (the instruction)"
            )
        if not request.openpi and session.instruction is None:
            raise RequestError("state", "no episode yet: send {'type': 'reset', 'instruction': ...} first")
        try:
            obs = self.spec.check(request.obs)
        except ObservationError as e:
            raise RequestError("observation", str(e), e.key, e.expected, e.got) from e

        def act() -> tuple[Any, float]:
            start = time.perf_counter()
            if request.openpi:  # a new episode only once the observation is known to be readable
                session.follow(request.instruction, request.new_episode)
                chosen = session.act_chunk(obs, request.extras)
            else:
                action, step, extras = session.act(obs, request.extras)
                chosen = action[None], step, extras
            return chosen, time.perf_counter() - start

        (actions, step, extras), seconds = await loop.run_in_executor(self._executor, act)
        # infer_ms: the policy alone; server_ms: from the frame's arrival (decode, check, queue, policy)
        timing = {"infer_ms": 1000 * seconds, "server_ms": 1000 * (time.perf_counter() - received)}
        return action_reply(request, actions, session.episode, step, timing, extras)

    def _process_request(self, connection: ServerConnection, request: HTTPRequest) -> Response | None:
        """Before the handshake: answer health probes; refuse a client without the right key (HTTP 401)."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        sent = request.headers.get("Authorization", "")
        if self._authorization is not None and not hmac.compare_digest(_digest(sent), self._authorization):
            self.stats["refused"] += 1
            logger.warning("refused a connection from %s: no valid API key", connection.remote_address)
            return connection.respond(
                http.HTTPStatus.UNAUTHORIZED, "a valid 'Authorization: Api-Key <key>' header is required\n"
            )
        return None


def _digest(text: str) -> bytes:
    return hashlib.sha256(text.encode("utf-8", "surrogateescape")).digest()


class ServerThread:
    """A PolicyServer running on a background thread with its own event loop (see serve_in_thread)."""

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="anytraj-serve", daemon=True)

    def _run(self) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.serve(started=lambda _: self._ready.set(), stop=self._stop)

        try:
            asyncio.run(main())
        except BaseException as e:  # e.g. the port is taken: raised by start()
            self._error = e
        finally:
            self._ready.set()

    def start(self, timeout: float = 30.0) -> ServerThread:
        self._thread.start()
        self._ready.wait(timeout)
        if self._error is not None:
            raise self._error
        return self

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def metadata(self) -> dict[str, Any]:
        return self.server.metadata

    def stop(self, timeout: float = 30.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> ServerThread:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_in_thread(policy: Policy, host: str = "127.0.0.1", port: int = 0, **kwargs: Any) -> ServerThread:
    """Start serving `policy` in the background; returns once the port is bound (`.port`)."""
    return ServerThread(PolicyServer(policy, host, port, **kwargs)).start()
