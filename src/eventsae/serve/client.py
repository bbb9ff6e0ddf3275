"""A client of ``eventsae serve`` in the project itself: the calls of ``openpi_client.WebsocketClientPolicy``.

``ServeClient(uri, api_key=None)`` connects (``ws://host:port``, or ``host`` and ``port`` as openpi's client takes
them), reads the metadata frame, and then ``infer(obs)`` sends one msgpack-numpy frame and returns the decoded
answer; an error answer (a text frame, ``error: ...`` or ``stop: ...``) raises ``RuntimeError`` holding its text, as
openpi's client does. ``get_server_metadata()``, ``reset()`` and ``close()`` complete the API, and the client is a
context manager. Where openpi's ``reset()`` sends nothing, this one ends the connection's episode on the server
(an ``end_episode`` control message, which needs no key), so that the next observation starts a new episode at
t = 0. Unlike openpi's client it does not wait forever for a server that is not there: a
refused connection raises after ``open_timeout`` seconds, and ``infer`` gives up after ``timeout`` seconds.

The server's tests drive it with this client where openpi-client is not installed, so that its security and governor
tests run on a plain install; where openpi-client is installed they use it, and the compatibility tests compare the
two wire formats.
"""

from __future__ import annotations

from typing import Any

from eventsae.serve.frames import pack, unpack


class ServeClient:
    """A synchronous websocket client of ``eventsae serve`` (see the module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, api_key: str | None = None, *,
                 timeout: float = 60.0, open_timeout: float = 10.0):
        from websockets.sync.client import connect

        uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            uri += f":{port}"
        self.uri = uri
        self.timeout = timeout
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        # entered at once and closed by close(): the connection outlives this call, as openpi's client's does
        self._ws = connect(uri, additional_headers=headers, compression=None, max_size=None,
                           open_timeout=open_timeout).__enter__()
        try:
            first = self._ws.recv(timeout=timeout)
            if isinstance(first, str):
                raise RuntimeError(f"Error in inference server:\n{first}")
            self._metadata = unpack(first)
        except BaseException:
            self._ws.close()
            raise

    def get_server_metadata(self) -> dict:
        return self._metadata

    def infer(self, obs: dict) -> Any:
        """Send one observation (or control message) and return the server's answer; RuntimeError on an error."""
        self._ws.send(pack(obs))
        reply = self._ws.recv(timeout=self.timeout)
        if isinstance(reply, str):
            raise RuntimeError(f"Error in inference server:\n{reply}")
        return unpack(reply)

    def reset(self) -> None:
        """End the connection's episode on the server (the next observation starts another at t = 0)."""
        self.infer({"eventsae": {"op": "end_episode"}})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> ServeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["ServeClient"]
