"""The one JSON encoder of SwingSafe: the wire and MCAP both use it."""
from __future__ import annotations

from typing import Any

import msgspec


def enc_hook(obj: Any) -> Any:
    """numpy scalars and arrays encode as plain JSON numbers and lists."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


ENCODER = msgspec.json.Encoder(enc_hook=enc_hook)
encode = ENCODER.encode
