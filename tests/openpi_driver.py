"""A robot loop's side of openpi-client, run in its own venv (openpi-client pins numpy < 2) by test_openpi.py.

The test process steps the simulator and sends each observation down this process's stdin; here
openpi-client's `WebsocketClientPolicy` (+ `ActionChunkBroker`) asks `anytraj serve` for the
action, which goes back up stdout. Frames both ways: a 4-byte big-endian length, then one msgpack
message in openpi's own numpy layout (`openpi_client.msgpack_numpy`). Imports only openpi-client,
numpy and the standard library.
"""

from __future__ import annotations

import struct
import sys
import traceback

from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy


def read(stream) -> dict | None:
    head = stream.read(4)
    if len(head) < 4:
        return None
    return msgpack_numpy.unpackb(stream.read(struct.unpack(">I", head)[0]))


def write(stream, message: dict) -> None:
    data = msgpack_numpy.packb(message)
    stream.write(struct.pack(">I", len(data)) + data)
    stream.flush()


def main() -> None:
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    client = broker = None
    while (message := read(stdin)) is not None:
        try:
            cmd = message["cmd"]
            if cmd == "connect":  # the five lines of a robot loop start here
                client = websocket_client_policy.WebsocketClientPolicy(
                    message["host"], message["port"], api_key=message.get("api_key")
                )
                broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=message["action_horizon"])
                reply = {"metadata": client.get_server_metadata()}
            elif cmd == "infer":  # one step: the broker asks the server only when its chunk is used up
                reply = {"result": broker.infer(message["obs"])}
            elif cmd == "infer_chunk":  # the server's reply itself, without the broker
                reply = {"result": client.infer(message["obs"])}
            elif cmd == "reset":
                broker.reset()
                reply = {}
            else:
                raise ValueError(f"unknown command {cmd!r}")
            write(stdout, {"ok": True, **reply})
        except Exception as e:  # reported to the test, which decides; the loop goes on
            write(stdout, {"ok": False, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()})


if __name__ == "__main__":
    main()
