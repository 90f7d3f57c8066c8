"""Configuration keys of the recorder service (recordings/README.md)."""
from services.common.config import Param

_S = "recorder"

PARAMS = [
    Param("recorder.dir", "recordings", "", "directory for recordings started from the control topic", service=_S),
    Param("recorder.out", "", "", "record to this file from start-up (swingsafe record --out); empty = wait for a "
          "start command", service=_S),
    Param("recorder.autostart", False, "", "start recording at start-up (into recorder.out, or a new file in "
          "recorder.dir)", service=_S),
    Param("recorder.all_rigs", False, "", "record every rig (swingsafe/*/**) instead of bus.rig only", service=_S),
    Param("recorder.max_loss_s", 1.0, "s", "a SIGKILL loses at most this much of the newest messages: the "
          "current chunk is flushed to the OS at least this often (bound: max(this, heartbeat period + 0.05 s))",
          0.1, 60.0, tunable=True, service=_S),
    Param("recorder.chunk_size_bytes", 1048576, "B", "uncompressed chunk size that closes a chunk early",
          4096, 268435456, service=_S),
    Param("recorder.compression", "zstd", "", "chunk compression", choices=("zstd", "lz4", "none"), service=_S),
    Param("recorder.zstd_level", 1, "", "zstd level of the chunks (1 is the fastest and, on SwingSafe sessions, "
          "smaller than 3; bench/bench_mcap.py measures size against speed)", 1, 22, service=_S),
    Param("recorder.foxglove", True, "", "also record the viz/* channels: the leg as foxglove.SceneUpdate and "
          "FrameTransforms at 50 Hz, gait events and trips as foxglove.Log", service=_S),
    Param("recorder.log_time", "wall", "", "MCAP log time: receive wall time (live) or the message's rig time t",
          choices=("wall", "rig"), service=_S),
    Param("recorder.min_free_gb", 1.0, "GB", "free space (10^9 bytes) the recordings folder must keep: a recording "
          "does not start with less, and one in progress is stopped and finalised when the free space falls "
          "below it; the recorder warns (recorder/state.warning, the dashboard) from min_free_gb / 0.8 down, "
          "i.e. once this minimum is 80% of the free space", 0.0, 100000.0, tunable=True, service=_S),
    Param("recorder.session", "", "", "session name for a recording started at start-up", service=_S),
    Param("recorder.notes", "", "", "notes stored in the session metadata of a recording started at start-up",
          service=_S),
]
