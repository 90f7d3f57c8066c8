"""Configuration keys of the clinician's dashboard (``web/``)."""
from services.common.config import Param

_S = "dashboard"

PARAMS = [
    Param("dashboard.host", "127.0.0.1", "", "address the dashboard binds to (127.0.0.1: this machine only; "
          "see deploy/ for serving it on a lab network behind TLS)", service=_S),
    Param("dashboard.port", 8080, "", "HTTP port of the dashboard (if busy, the next free one is taken and "
          "reported in the log and in status/dashboard counters.port)", 1, 65535, service=_S),
    Param("dashboard.passcode", "", "", "clinician passcode; empty = generate one at start and print it once",
          service=_S),
    Param("dashboard.scene_hz", 40.0, "Hz", "3-D scene update rate (server-side decimation; viser coalesces "
          "within 1/60 s); above 30 so that a loaded machine's late ticks still leave at least 30 Hz",
          5.0, 60.0, service=_S),
    Param("dashboard.panel_hz", 10.0, "Hz", "highest update rate of the knee/ankle/hip panels (they update "
          "at each replan, no faster)", 1.0, 30.0, service=_S),
    Param("dashboard.status_hz", 4.0, "Hz", "update rate of the status and health text", 1.0, 10.0, service=_S),
    Param("dashboard.history_hz", 200.0, "Hz", "rate at which 1 kHz pose topics are kept for traces and "
          "measured angles (the latest sample is always drawn)", 50.0, 1000.0, service=_S),
    Param("dashboard.rigs", "sim0,sim1", "", "comma-separated rigs the rig selector offers", service=_S),
    Param("dashboard.recordings_dir", "recordings", "", "folder of recordings the replay browser opens "
          "(nothing outside it is opened)", service=_S),
    Param("dashboard.max_login_failures", 5, "", "wrong passcodes in a row before a browser is locked out "
          "for dashboard.lockout_s", 1, 100, service=_S),
    Param("dashboard.lockout_s", 30.0, "s", "lockout after too many wrong passcodes", 0.0, 3600.0, service=_S),
]
