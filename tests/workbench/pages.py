"""A viser client without a browser, for the workbench tests: a websocket that registers as a page does (its
first camera message), keeps every message the server sends it (decoded, in order) and sends what a page sends
when its user moves a control. To the server it is a browser tab: it gets its own `ClientView`."""

import asyncio
import contextlib
import threading

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages
from websockets.asyncio.client import connect


def camera_message() -> _messages.ViewerCameraMessage:
    """The camera report a page sends first (viser counts a client as connected once it has one)."""
    return _messages.ViewerCameraMessage(
        (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 1.0, 0.01, 100.0, 480, 640, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    )


def encode(message) -> bytes:
    return msgspec.msgpack.encode(message.as_serializable_dict())


def decode(raw: bytes) -> list[dict]:
    """The messages of one websocket frame of viser's wire format (zstd msgpack, then 8-byte aligned binary
    buffers), arrays as numpy arrays."""
    size, packed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    payload = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(raw[16 : 16 + packed], max_output_size=size)
    )
    buffers, offset = [], 16 + packed
    for n in payload["binaryBufferLengths"]:
        offset += -offset % 8
        buffers.append(raw[offset : offset + n])
        offset += n

    def arrays(value):
        if isinstance(value, dict) and "__binary_index" in value:
            return np.frombuffer(buffers[value["__binary_index"]], value["dtype"])
        if isinstance(value, dict):
            return {k: arrays(v) for k, v in value.items()}
        if isinstance(value, list):
            return [arrays(v) for v in value]
        return value

    return [arrays(m) for m in payload["messages"]]


class Page:
    """One connected client (see the module docstring); `close()` disconnects it."""

    def __init__(self, port: int):
        self.messages: list[dict] = []
        self.loop = asyncio.new_event_loop()
        self.ready, self.closed, self._closing = threading.Event(), threading.Event(), threading.Event()
        self._thread = threading.Thread(
            target=self.loop.run_until_complete, args=(self._run(port),), daemon=True
        )
        self._thread.start()
        assert self.ready.wait(10)

    async def _run(self, port: int) -> None:
        async with connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        ) as ws:
            self.ws = ws
            await ws.send(encode(camera_message()))
            self.ready.set()
            while not self._closing.is_set():
                with contextlib.suppress(TimeoutError):
                    self.messages += decode(await asyncio.wait_for(ws.recv(), 0.1))
        self.closed.set()

    def set(self, handle, value) -> None:
        """Send what the page sends when its user sets the control `handle` to `value`."""
        message = _messages.GuiUpdateMessage(handle._impl.uuid, {"value": value})
        asyncio.run_coroutine_threadsafe(self.ws.send(encode(message)), self.loop).result(5)

    def scene(self, since: int = 0) -> list[dict]:
        """Scene messages received after the first `since` messages."""
        return [m for m in self.messages[since:] if m.get("name", "").startswith("/")]

    def last(self, name: str, prop: str):
        """The last value of a node's property this page received (at its creation or in an update)."""
        for m in reversed(self.messages):
            if m.get("name") != name:
                continue
            if prop == "visible" and m["type"] == "SetSceneNodeVisibilityMessage":
                return m["visible"]
            if prop in m.get("updates", {}):
                return m["updates"][prop]
            if prop in m.get("props", {}):
                return m["props"][prop]
        return None

    def close(self) -> None:
        self._closing.set()
        assert self.closed.wait(10)
        self._thread.join(timeout=5)
