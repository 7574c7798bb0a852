"""Serving command: serve (a trained policy to robots over a websocket; see anytraj.serving)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from contextlib import nullcontext
from pathlib import Path

from anytraj.cli.common import non_negative_int, positive_int

API_KEY_ENV = "ANYTRAJ_API_KEY"


def cmd_serve(args: argparse.Namespace) -> int:
    from anytraj.policies import load_policy
    from anytraj.serving import PolicyServer
    from anytraj.training.rng import torch_threads

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if args.port > 65535:
        raise ValueError(f"--port must be at most 65535, got {args.port}")
    # --api-key wins over the environment; the key itself is never printed or logged
    api_key = args.api_key if args.api_key is not None else os.environ.get(API_KEY_ENV) or None
    policy = load_policy(args.checkpoint)
    server = PolicyServer(policy, args.host, args.port, max_message_bytes=args.max_message_mb * 2**20, api_key=api_key)

    def started(s: PolicyServer) -> None:
        if api_key:
            logging.getLogger("anytraj.serving").info("clients need the API key (header 'Authorization: Api-Key ...')")
        else:
            logging.getLogger("anytraj.serving").warning(
                "no API key: anyone who reaches %s may drive the robot (--api-key or %s to require one)",
                s.url,
                API_KEY_ENV,
            )
        print(f"serving the {s.metadata['policy']} policy {args.checkpoint} at {s.url}")
        print("metadata: " + json.dumps(s.metadata, indent=2))
        print("Ctrl-C stops the server", flush=True)

    try:
        with torch_threads(args.threads) if args.threads else nullcontext():
            server.serve_forever(started)
    except KeyboardInterrupt:
        stats = server.stats
        print(
            f"\nserver stopped: {stats['connections']} connections, {stats['requests']} requests, "
            f"{stats['errors']} errors",
            file=sys.stderr,
            flush=True,
        )
    return 0


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve a trained policy to robots (websocket + msgpack; client: anytraj.client.PolicyClient)",
        description="Serve a policy checkpoint: each connection gets the metadata first, then one action "
        "per observation, with its own episode state. anytraj.client and openpi-client's WebsocketClientPolicy "
        "both drive it. Protocol: the docstring of anytraj.client.",
    )
    p.add_argument("checkpoint", type=Path, help="policy checkpoint folder, e.g. runs/atm/last")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (0.0.0.0: every interface)")
    p.add_argument("--port", type=non_negative_int, default=8000, help="port (0: a free one, printed at start)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads for inference (default: torch's)")
    p.add_argument("--max-message-mb", type=positive_int, default=64, help="largest request accepted, in MiB")
    p.add_argument(
        "--api-key",
        default=None,
        help=f"require this key from every client (header 'Authorization: "
        f"Api-Key <key>', as openpi-client sends it); default: ${API_KEY_ENV}, which keeps it out of `ps`",
    )
    p.set_defaults(func=cmd_serve)
