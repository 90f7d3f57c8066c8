"""The GP model file: versioned JSON holding everything a :class:`HipPredictor` needs.

Layout (``format = "swingsafe.hip-gp"``, ``version = 1``)::

    {"format": ..., "version": 1, "checksum": "sha256:<hex>", "body": {
        "units": {...},                       # what every number is in
        "rate_hz": 100.0,                     # conditioning grid of the RQ fit
        "outputs": {"thigh_angle": OUT, "hip_height": OUT},
        "provenance": {"recordings": [...], "swings": n, "samples": n, "created": ISO-8601 UTC,
                       "software": "swingsafe x.y.z", "fit": {...}}}}

    OUT = {"kernel": "se", "variance", "lengthscale", "noise_variance", "jitter",   # FITC, normalised units
           "offset", "scale", "n_train",                # y = offset + scale · f
           "inducing_s": [M], "Luu": [M][M], "L": [M][M], "gamma": [M],          # stable-form factors
           "rq": {"variance", "lengthscale", "alpha", "white_variance"}}           # physical units

The checksum is over the canonical JSON of ``body`` (sorted keys, no spaces), so
a truncated or hand-edited file is refused; on load ``Luu`` is also recomputed
from the inducing inputs and hyperparameters and must match.  Every refusal is
a :class:`UserError` naming the file and what is wrong.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import cholesky

from services.common.errors import UserError
from services.prediction import fitc
from services.prediction.hip_predictor import HipPredictor, OutputModel
from services.prediction.rq import RQParams

FORMAT = "swingsafe.hip-gp"
VERSION = 1
OUTPUT_KEYS = ("thigh_angle", "hip_height")
UNITS = {
    "input": "swing time since toe-off, s",
    "thigh_angle": "rad (global thigh angle, flexion positive)",
    "hip_height": "m (hip joint above ground)",
    "fitc": "variance, noise_variance: normalised units of f, y = offset + scale*f; lengthscale, inducing_s: s",
    "rq": "variance, white_variance: output units squared; lengthscale: s; alpha: 1",
}


def _software() -> str:
    try:
        from importlib.metadata import version
        return f"swingsafe {version('swingsafe')}"
    except Exception:  # noqa: BLE001 - provenance only
        return "swingsafe"


def _checksum(body: dict) -> str:
    canon = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "sha256:" + hashlib.sha256(canon.encode()).hexdigest()


def _out_dict(om: OutputModel) -> dict[str, Any]:
    g = om.gp
    return {"kernel": "se", "variance": g.hyper.variance, "lengthscale": g.hyper.lengthscale,
            "noise_variance": g.hyper.noise_variance, "jitter": g.jitter, "offset": g.offset,
            "scale": g.scale, "n_train": int(g.n_train), "inducing_s": g.z.tolist(),
            "Luu": g.Luu.tolist(), "L": g.L.tolist(), "gamma": g.gamma.tolist(),
            "rq": {"variance": om.rq.variance, "lengthscale": om.rq.lengthscale,
                   "alpha": om.rq.alpha, "white_variance": om.rq.white_variance}}


def to_dict(pred: HipPredictor, recordings: list[str] | tuple[str, ...] = (),
            created: str | None = None) -> dict[str, Any]:
    info = dict(pred.info)
    info.pop("provenance", None)
    body = {
        "units": UNITS,
        "rate_hz": float(pred.rate_hz),
        "outputs": {"thigh_angle": _out_dict(pred.thigh), "hip_height": _out_dict(pred.height)},
        "provenance": {
            "recordings": [str(r) for r in recordings],
            "swings": int(info.get("swings", 0)),
            "samples": int(info.get("samples", 0)),
            "created": created or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "software": _software(),
            "fit": _jsonable(info),
        },
    }
    return {"format": FORMAT, "version": VERSION, "checksum": _checksum(body), "body": body}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x if isinstance(x, (str, type(None))) else str(x)


def save(path: str | Path, pred: HipPredictor, recordings=(), created: str | None = None) -> Path:
    """Write atomically (temporary file, then rename), so a crash never leaves half a model."""
    path = Path(path)
    doc = to_dict(pred, recordings, created)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------ loading
class _Bad(Exception):
    pass


def _num(d: dict, key: str, where: str, positive: bool = False) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _Bad(f"{where}.{key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise _Bad(f"{where}.{key}: expected > 0, got {v!r}")
    return float(v)


def _arr(d: dict, key: str, where: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(d.get(key), dtype=float)
    except (TypeError, ValueError):
        raise _Bad(f"{where}.{key}: not a numeric array") from None
    if a.shape != shape:
        raise _Bad(f"{where}.{key}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise _Bad(f"{where}.{key}: contains NaN or inf")
    return a


def _out_from(d: Any, where: str) -> OutputModel:
    if not isinstance(d, dict):
        raise _Bad(f"{where}: expected an object")
    if d.get("kernel") != "se":
        raise _Bad(f"{where}.kernel: expected 'se', got {d.get('kernel')!r}")
    hyp = fitc.FitcHyper(_num(d, "variance", where, True), _num(d, "lengthscale", where, True),
                         _num(d, "noise_variance", where, True))
    jitter = _num(d, "jitter", where)
    z = np.asarray(d.get("inducing_s"), dtype=float) if isinstance(d.get("inducing_s"), list) else None
    if z is None or z.ndim != 1 or z.size < 2:
        raise _Bad(f"{where}.inducing_s: expected a list of at least 2 times")
    M = z.size
    z = _arr(d, "inducing_s", where, (M,))
    Luu = _arr(d, "Luu", where, (M, M))
    L = _arr(d, "L", where, (M, M))
    gamma = _arr(d, "gamma", where, (M,))
    for name, T in (("Luu", Luu), ("L", L)):
        if np.any(np.triu(T, 1) != 0) or np.any(np.diag(T) <= 0):
            raise _Bad(f"{where}.{name}: not a lower-triangular factor with a positive diagonal")
    ref = cholesky(fitc.se_kernel(z, z, hyp.variance, hyp.lengthscale) + jitter * np.eye(M), lower=True)
    if not np.allclose(ref, Luu, rtol=1e-8, atol=1e-10 * math.sqrt(hyp.variance)):
        raise _Bad(f"{where}.Luu: does not match the inducing inputs and hyperparameters")
    n_train = d.get("n_train", 0)
    if not isinstance(n_train, int) or n_train < 0:
        raise _Bad(f"{where}.n_train: expected a count")
    gp = fitc.FitcPosterior(hyp, z, Luu, L, gamma, jitter, _num(d, "offset", where),
                            _num(d, "scale", where, True), n_train)
    rqd = d.get("rq")
    if not isinstance(rqd, dict):
        raise _Bad(f"{where}.rq: expected an object")
    w = where + ".rq"
    rq = RQParams(_num(rqd, "variance", w, True), _num(rqd, "lengthscale", w, True),
                  _num(rqd, "alpha", w, True), _num(rqd, "white_variance", w, True))
    return OutputModel(gp, rq)


def from_dict(doc: Any) -> HipPredictor:
    """Build a predictor from a parsed document; raises ``_Bad`` with the reason."""
    if not isinstance(doc, dict) or "format" not in doc:
        raise _Bad("not a SwingSafe hip GP model (no 'format' field)")
    if doc["format"] != FORMAT:
        raise _Bad(f"not a SwingSafe hip GP model (format {doc['format']!r}, expected {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise _Bad(f"model format version {doc.get('version')!r} is not supported; this build reads "
                   f"version {VERSION} (retrain with `swingsafe train-gp`)")
    body = doc.get("body")
    if not isinstance(body, dict):
        raise _Bad("corrupt: no 'body' object")
    try:
        want = _checksum(body)
    except (TypeError, ValueError):
        raise _Bad("corrupt: body is not plain JSON") from None
    if doc.get("checksum") != want:
        raise _Bad("corrupt: checksum mismatch (the file was truncated or edited)")
    outs = body.get("outputs")
    if not isinstance(outs, dict) or set(outs) != set(OUTPUT_KEYS):
        raise _Bad(f"corrupt: outputs must be exactly {', '.join(OUTPUT_KEYS)}")
    rate = _num(body, "rate_hz", "body", True)
    thigh = _out_from(outs["thigh_angle"], "outputs.thigh_angle")
    height = _out_from(outs["hip_height"], "outputs.hip_height")
    if thigh.gp.n_inducing != height.gp.n_inducing:
        raise _Bad("corrupt: the two outputs have different numbers of inducing inputs")
    prov = body.get("provenance") if isinstance(body.get("provenance"), dict) else {}
    info = dict(prov.get("fit") or {}) if isinstance(prov.get("fit"), dict) else {}
    info["provenance"] = prov
    return HipPredictor(thigh, height, rate_hz=rate, info=info)


def load(path: str | Path) -> HipPredictor:
    """Read a model file; any problem is a one-line :class:`UserError` naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{path}: no such GP model file") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a SwingSafe hip GP model (binary, not JSON text)") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read GP model file: {e.strerror or e}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not a SwingSafe hip GP model (not JSON: {e.msg} at line {e.lineno})") from None
    try:
        return from_dict(doc)
    except _Bad as e:
        raise UserError(f"{path}: {e}") from None
