"""The resolution of every recorded quantity: one table that the sensor models, the publishers,
the message schemas, the writer and ``recordings/README.md`` all read (issue 25).

Each quantity is recorded at the resolution it really has, and produced at it in the first
place, as hardware does:

* **sensors** quantise like the parts they model (:data:`SENSOR_PARTS`): the IMU to its 16-bit
  output word over its range, the encoders to their counts (14 bits a turn, an AS5048B), the 1-D
  LIDAR to its 1 mm step, the load cell to its 16-bit ADC over its range.  Their steps are binary
  (e.g. 4000/65536 °/s), so the value is then written with the fewest decimals whose rounding stays
  within a quarter step (:func:`decimals_for`): the count is recoverable exactly, and the JSON short;
* **truth** at motion-capture precision: 0.1 mm and 0.01°;
* **estimates, forecasts and plans** at 0.01 mm and 0.001°, far below their own error.

Why decimals: msgspec writes a float as the shortest text that reads back to the same double, so
a value rounded *in decimal* prints as those digits and no more.  :func:`rnd` is
``round(x · 10^d) / 10^d``: the division of a whole number by the exact power of ten is correctly
rounded, so the result is the double nearest to the decimal (``numpy.rint(a · 10^d) / 10^d``, the
vectorised form the estimator uses, gives the same doubles); a value formed as ``k * 0.001`` is
not (``3 * 0.1`` prints 0.30000000000000004).  It is also 3× cheaper than ``round(x, d)``.

``python -m schemas.resolution`` prints the Markdown table of ``recordings/README.md``
(a test keeps the two equal).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

G = 9.81

# ---------------------------------------------------------------- the parts the sensors model
IMU_WORD_BITS = 16           # 3-Space / MEMS IMU output word (gyro and accelerometer)
ENCODER_BITS = 14            # AS5048B magnetic absolute encoder: 14 bits a turn, 0.022°
LIDAR_STEP_M = 0.001         # SICK OD1000 output step
LOAD_ADC_BITS = 16           # pylon load cell amplifier ADC, over ±range
GYRO_RANGE_DPS = 2000.0      # the defaults of sensors.imu.gyro_range_dps, accel_range_g, load.range_n
ACCEL_RANGE_G = 8.0
LOAD_RANGE_N = 3000.0
ENCODER_VELOCITY_DPS = 0.1   # the drive's filtered velocity estimate, as it reports it (one count a
                             # millisecond is 22 °/s: a finer figure would be filter noise)


def word_step(full_scale: float, bits: int) -> float:
    """One LSB of a signed ``bits``-bit word over ±``full_scale``."""
    return 2.0 * full_scale / (1 << int(bits))


def decimals_for(step: float) -> int:
    """The fewest decimals whose unit is at most half of ``step``: the rounding (≤ half a unit of the
    last digit) stays within a quarter step, so a value on a binary grid written in decimal keeps
    every count distinct and recoverable (``round(x / step)``)."""
    if not step > 0:
        raise ValueError(f"step {step}: must be positive")
    return max(0, math.ceil(-math.log10(step / 2.0) - 1e-12))


def decimals_of(step: float) -> int:
    """A power of ten is written with its own decimals (0.001 → 3); any other step (a binary LSB)
    with :func:`decimals_for`'s."""
    d = round(-math.log10(step))
    return d if math.isclose(10.0 ** -d, step, rel_tol=1e-9) else decimals_for(step)


@dataclass(frozen=True)
class Res:
    """One quantity's resolution: values are multiples of ``step`` (``unit``), written with
    ``decimals`` decimals; ``sig`` > 0 means ``sig`` significant digits instead (a variance)."""
    step: float
    unit: str
    what: str
    decimals: int = -1
    sig: int = 0

    def __post_init__(self):
        if self.decimals < 0 and not self.sig:
            object.__setattr__(self, "decimals", decimals_of(self.step))

    @property
    def binary(self) -> bool:
        """The step is not a power of ten (a sensor's LSB): the decimals only write it."""
        return not self.sig and not math.isclose(self.step, 10.0 ** -self.decimals, rel_tol=1e-9)

    def text(self) -> str:
        """How the schemas' descriptions and the README say it."""
        if self.sig:
            return f"resolution {self.sig} significant digits ({self.what})"
        s = f"resolution {_num(self.step)} {self.unit}".rstrip()
        if self.binary:
            s += f", written with {self.decimals} decimals"
        return f"{s} ({self.what})"


def _num(x: float) -> str:
    return f"{x:.6g}" if x < 1e-3 or not math.isclose(x, round(x, 6)) else f"{round(x, 6):g}"


_D2R = math.pi / 180.0
TABLE: dict[str, Res] = {
    # time
    "time": Res(1e-6, "s", "rig time, 1 µs; the rig ticks at 1 kHz, so sensor and truth times are whole ms"),
    # sensors (the defaults of the sensors.* knobs; SensorSuite derives its own from the knobs in force)
    "gyro": Res(word_step(GYRO_RANGE_DPS, IMU_WORD_BITS) * _D2R, "rad/s",
                f"{IMU_WORD_BITS}-bit word over ±{GYRO_RANGE_DPS:g} °/s: {word_step(GYRO_RANGE_DPS, IMU_WORD_BITS):.4f} °/s"),
    "accel": Res(word_step(ACCEL_RANGE_G * G, IMU_WORD_BITS), "m/s²",
                 f"{IMU_WORD_BITS}-bit word over ±{ACCEL_RANGE_G:g} g"),
    "lidar_range": Res(LIDAR_STEP_M, "m", "1-D LIDAR output step, 1 mm"),
    "encoder_angle": Res(360.0 / (1 << ENCODER_BITS), "deg", f"{ENCODER_BITS}-bit absolute encoder a turn (AS5048B)"),
    "encoder_velocity": Res(ENCODER_VELOCITY_DPS, "deg/s", "the drive's filtered first difference of the counts"),
    "load": Res(word_step(LOAD_RANGE_N, LOAD_ADC_BITS), "N", f"{LOAD_ADC_BITS}-bit ADC over ±{LOAD_RANGE_N:g} N"),
    # truth: motion capture and force plate
    "truth_position": Res(1e-4, "m", "motion capture, 0.1 mm"),
    "truth_angle": Res(0.01, "deg", "motion capture, 0.01°"),
    "truth_quat": Res(1e-4, "", "motion capture orientation, ≈ 0.01°"),
    "truth_force": Res(0.1, "N", "force plate, 0.1 N"),
    "truth_impulse": Res(1e-4, "N·s", "integrated contact force"),
    # estimates, forecasts, plans: far below their own error
    "est_position": Res(1e-5, "m", "estimate, 0.01 mm"),
    "est_velocity": Res(1e-4, "m/s", "estimate, 0.1 mm/s"),
    "est_angle": Res(1e-3, "deg", "estimate, forecast or plan, 0.001°"),
    "est_quat": Res(1e-5, "", "estimate orientation, ≈ 0.001°"),
    "est_cov": Res(0.0, "", "a variance: relative, not absolute; 2 digits give its standard deviation to 3%", sig=2),
    "plan_coeff": Res(1e-4, "deg", "spline coefficient; the plan it sums to within 0.001°"),
    "duration_ms": Res(1e-3, "ms", "1 µs"),
}


def res(name: str) -> Res:
    return TABLE[name]


# ---------------------------------------------------------------- rounding at the publishers
def rnd(x: float, decimals: int) -> float:
    """``x`` on the decimal grid: prints as at most ``decimals`` decimals (NaN and ±inf pass)."""
    p = 10 ** decimals
    return round(x * p) / p if x - x == 0.0 else x


def rnd_list(xs: Iterable[float], decimals: int) -> list[float]:
    p = 10 ** decimals
    return [round(x * p) / p if x - x == 0.0 else x for x in xs]


def rnd_sig(x: float, sig: int = 3) -> float:
    """``x`` to ``sig`` significant digits (a variance spans decades: a fixed step would zero it):
    ``rnd(x, sig − 1 − ⌊log10 |x|⌋)``, or whole multiples of the power of ten above the point."""
    if x == 0.0 or not x - x == 0.0:
        return x
    k = sig - 1 - math.floor(math.log10(abs(x)))
    if k >= 0:
        p = 10.0 ** k
        return round(x * p) / p
    p = 10.0 ** -k
    return round(x / p) * p


def rnd_sig_array(a, sig: int = 3) -> list[float]:
    """:func:`rnd_sig` over an array (the same doubles), as a list: vectorised when every value is in
    (0, 1), as variances in SI units are, else value by value."""
    import numpy as np

    a = np.asarray(a, dtype=float)
    if a.size and a.min() > 0.0 and a.max() < 1.0:     # then sig − 1 − ⌊log10 x⌋ ≥ sig − 1 > 0
        p = 10.0 ** (sig - 1 - np.floor(np.log10(a)))
        return (np.rint(a * p) / p).tolist()
    return [rnd_sig(x, sig) for x in a.tolist()]


def on_step(x: float, step: float, decimals: int) -> float:
    """A reading quantised like a part: whole counts of ``step``, then written in ``decimals`` decimals."""
    p = 10 ** decimals
    return round(round(x / step) * step * p) / p


def quantise(x: float, name: str) -> float:
    """``x`` at quantity ``name``'s resolution (the table's defaults)."""
    r = TABLE[name]
    if r.sig:
        return rnd_sig(x, r.sig)
    return on_step(x, r.step, r.decimals) if r.binary else rnd(x, r.decimals)


def on_grid(x: float, name: str) -> bool:
    """Whether a recorded value lies on its quantity's grid (exactly what :func:`quantise` gives)."""
    if not math.isfinite(x):
        return True
    return quantise(x, name) == x


# ---------------------------------------------------------------- messages, by their fields' metadata
def _deep(v, d: int):
    """``v`` (a float, None, or nested lists of them) rounded to ``d`` decimals."""
    if v.__class__ is float:
        return rnd(v, d)
    if v.__class__ is list:
        return [_deep(x, d) for x in v]
    return v


def _deep_sig(v, sig: int):
    if v.__class__ is float:
        return rnd_sig(v, sig)
    if v.__class__ is list:
        return [_deep_sig(x, sig) for x in v]
    return v


def _rounder(annotation, r: Res):
    """A function rounding one field's value, specialised to its shape (scalar, list, deeper)."""
    import typing

    base = typing.get_args(annotation)[0] if typing.get_origin(annotation) is typing.Annotated else annotation
    if r.sig:
        sig = r.sig
        return lambda v: _deep_sig(v, sig)
    d = r.decimals
    p = 10 ** d
    if base is float:
        return lambda v: round(v * p) / p if v.__class__ is float and v - v == 0.0 else v
    if typing.get_origin(base) is list and typing.get_args(base)[0] is float:
        return lambda v: [round(x * p) / p if x - x == 0.0 else x for x in v]
    return lambda v: _deep(v, d)


_PLANS: dict[type, tuple] = {}


def _plan(tp: type) -> tuple:
    """Per message type: (field, rounder) for its resolved fields, (field, is_list) for nested messages."""
    p = _PLANS.get(tp)
    if p is None:
        import typing

        from schemas import messages as m

        hints = typing.get_type_hints(tp, include_extras=True)
        own = [(f, _rounder(hints[f], TABLE[q])) for _, f, q in m.resolution_fields([tp])]
        nested = []
        for f in tp.__struct_fields__:
            h = hints[f]
            base = typing.get_args(h)[0] if typing.get_origin(h) is typing.Annotated else h
            if isinstance(base, type) and issubclass(base, m.Msg):
                nested.append((f, False))
            elif typing.get_origin(base) is list:
                a = typing.get_args(base)[0]
                if isinstance(a, type) and issubclass(a, m.Msg):
                    nested.append((f, True))
        p = _PLANS[tp] = (tuple(own), tuple(nested))
    return p


def quantise_msg(msg):
    """``msg`` (a message Struct) with every field at its resolution, in place; returns it.

    The publishers call this on what they send (the estimator, the predictor, the planner, the
    rig's truth), so the bus, the recordings and the dashboard all carry the same values; the
    sensors quantise in their models (:class:`services.acquisition.sensors.SensorSuite`)."""
    own, nested = _plan(type(msg))
    for f, r in own:
        setattr(msg, f, r(getattr(msg, f)))
    for f, many in nested:
        v = getattr(msg, f)
        if many:
            for x in v:
                quantise_msg(x)
        elif v is not None:
            quantise_msg(v)
    return msg


def off_grid(msg, path: str = "") -> list[str]:
    """The fields of ``msg`` (nested included) whose values are not on their grid: ``[]`` when all are.
    Uses the table's defaults (a sensor run with other knobs has other steps)."""
    import typing

    from schemas import messages as m

    bad = []
    tp = type(msg)
    for _, f, q in m.resolution_fields([tp]):
        for x in _flat(getattr(msg, f)):
            if not on_grid(x, q):
                bad.append(f"{path}{tp.__name__}.{f}={x!r} ({q})")
                break
    for f, many in _plan(tp)[1]:
        v = getattr(msg, f)
        for x in (v if many else [v] if v is not None else []):
            bad += off_grid(x, f"{path}{f}.")
    return bad


def _flat(v):
    if isinstance(v, list):
        for x in v:
            yield from _flat(x)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        yield float(v)


# ---------------------------------------------------------------- documents
def metadata() -> dict[str, str]:
    """The table as a recording's ``resolution`` metadata record (quantity → step, unit, decimals)."""
    out = {}
    for k, r in TABLE.items():
        out[k] = (f"{r.sig} significant digits" if r.sig
                  else f"{r.step!r} {r.unit}; {r.decimals} decimals".replace(" ;", ";"))
    return out


def markdown(fields: dict[str, list[str]] | None = None) -> str:
    """The README's table: quantity, resolution, where it comes from, and the fields that carry it."""
    if fields is None:
        fields = fields_by_quantity()
    rows = ["| quantity | resolution | written with | fields |", "|---|---|---|---|"]
    for k, r in TABLE.items():
        if r.sig:
            step, dec = "relative", f"{r.sig} significant digits"
        else:
            step, dec = f"{_num(r.step)} {r.unit}".rstrip(), f"{r.decimals} decimals"
        by_type: dict[str, list[str]] = {}
        for tf in fields.get(k, []):
            t, f = tf.split(".", 1)
            by_type.setdefault(t, []).append(f)
        fs = "; ".join(f"{t}: " + ", ".join(f"`{f}`" for f in fl) for t, fl in by_type.items())
        rows.append(f"| `{k}` | {step} ({r.what}) | {dec} | {fs} |")
    return "\n".join(rows) + "\n"


def fields_by_quantity() -> dict[str, list[str]]:
    """``Type.field`` names per quantity, from the message Structs' field metadata."""
    from schemas import messages as m

    out: dict[str, list[str]] = {}
    for tp, field, q in m.resolution_fields():
        out.setdefault(q, []).append(f"{tp.__name__}.{field}")
    return out


if __name__ == "__main__":
    print(markdown(), end="")
