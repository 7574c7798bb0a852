"""Serving a trained policy to a robot over a websocket (`anytraj serve`); the client is `anytraj.client`.

from anytraj.serving import PolicyServer, serve_in_thread
"""

from anytraj.serving.observation import ArraySpec, ObservationError, ObservationSpec
from anytraj.serving.protocol import Request, RequestError
from anytraj.serving.server import PolicyServer, ServerThread, policy_metadata, serve_in_thread
from anytraj.serving.session import PolicySession, episode_copy

__all__ = [
    "ArraySpec",
    "ObservationError",
    "ObservationSpec",
    "PolicyServer",
    "PolicySession",
    "Request",
    "RequestError",
    "ServerThread",
    "episode_copy",
    "policy_metadata",
    "serve_in_thread",
]
