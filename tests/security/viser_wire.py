"""A raw viser websocket client: what a forged browser can send, without the page.

viser 1.1.1's wire protocol (``viser/infra/_infra.py``, ``viser/client/src/WebsocketInterface.tsx``):
the subprotocol ``viser-v<version>``; server → client frames are ``[u64 msgpack size][u64 zstd
size][zstd(msgpack {"messages": [...], ...})][binary buffers]``; client → server frames are one
msgpack dict per message with its class name in ``"type"``.  A client counts as connected (and the
dashboard builds its controls) after its first ``ViewerCameraMessage``.
"""
from __future__ import annotations

import socket
import threading
import time

import msgspec
import viser
import zstandard
from websockets.sync.client import connect

CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, -2.0, 1.0],
          "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800,
          "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0]}


def decode_frame(raw: bytes) -> list[dict]:
    n = int.from_bytes(raw[0:8], "little")
    m = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + m], max_output_size=n)
    return list(msgspec.msgpack.decode(inner).get("messages", []))


class WireClient:
    """One websocket connection to a viser server; collects every message it is sent."""

    def __init__(self, url: str, origin: str | None = None, headers: dict | None = None, host: str | None = None):
        """``host``: connect to ``url``'s address but name this host (DNS rebinding: Host and URL say it)."""
        ws_url = url.replace("http://", "ws://").rstrip("/") + "/"
        sock = None
        if host is not None:
            hp = ws_url.split("//", 1)[1].rstrip("/")
            addr, port = hp.rsplit(":", 1)
            sock = socket.create_connection((addr, int(port)), timeout=10)
            ws_url = f"ws://{host}:{port}/"
        self.ws = connect(ws_url, sock=sock, subprotocols=[f"viser-v{viser.__version__}"], origin=origin,
                          additional_headers=dict(headers or {}), max_size=2 ** 26, open_timeout=10)
        self.messages: list[dict] = []
        self._lock = threading.Lock()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        try:
            for raw in self.ws:
                if isinstance(raw, bytes):
                    msgs = decode_frame(raw)
                    with self._lock:
                        self.messages.extend(msgs)
        except Exception:  # noqa: BLE001 - connection closed
            pass

    def send(self, msg: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(msg))

    def hello(self) -> None:
        self.send(CAMERA)

    def snapshot(self) -> list[dict]:
        with self._lock:
            return list(self.messages)

    def widgets(self) -> dict[str, dict]:
        """uuid → its newest state (creation props merged with later updates)."""
        out: dict[str, dict] = {}
        for m in self.snapshot():
            t = m.get("type", "")
            if "uuid" in m and "props" in m and t.startswith("Gui"):
                out[m["uuid"]] = {"type": t, "value": m.get("value"), **m["props"]}
            elif t == "GuiUpdateMessage" and m.get("uuid") in out:
                out[m["uuid"]].update(m["updates"])
            elif t == "GuiRemoveMessage":
                out.pop(m.get("uuid"), None)
        return out

    def find(self, label: str, type_prefix: str = "Gui", timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for uuid, w in self.widgets().items():
                if w.get("label") == label and w["type"].startswith(type_prefix):
                    return uuid
            time.sleep(0.1)
        raise TimeoutError(f"no widget {label!r}; labels: {sorted({w.get('label') for w in self.widgets().values()})}")

    def set(self, uuid: str, **updates) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})

    def click(self, uuid: str) -> None:
        self.set(uuid, value=True)

    def texts(self) -> str:
        """Every markdown/html content this client has been sent, newest state per widget."""
        return "\n".join(str(w.get("content", w.get("_markdown", ""))) for w in self.widgets().values())

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001
            pass
        self._t.join(2)
