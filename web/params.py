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
    Param("dashboard.sessions_refresh_s", 5.0, "s", "the Sessions panel reads the recordings' summaries again this "
          "often (and when a recording ends)", 0.5, 600.0, service=_S),
    Param("dashboard.sessions_max", 500, "", "newest recordings the Sessions panel lists", 1, 100000, service=_S),
    Param("dashboard.report_reestimate_max_s", 120.0, "s", "a Sessions report re-runs the EKF without the LIDAR "
          "(the no-LIDAR RMSE, as much CPU as the session lasted) only for sessions up to this long", 0.0,
          86400.0, service=_S),
    Param("dashboard.max_login_failures", 5, "", "wrong passcodes in a row before a browser is locked out "
          "for dashboard.lockout_s", 1, 100, service=_S),
    Param("dashboard.lockout_s", 30.0, "s", "lockout after too many wrong passcodes or passwords (per account "
          "and per source address; survives reconnects and restarts)", 0.0, 3600.0, service=_S),
    Param("dashboard.idle_timeout_s", 900.0, "s", "a logged-in browser without a steering action or login for "
          "this long is logged out (0 = never)", 0.0, 86400.0, service=_S),
    Param("dashboard.state_dir", "", "", "the lab's state folder (accounts users.json, lockout.json, audit.jsonl, "
          "request counters); empty = $SWINGSAFE_STATE_DIR or recordings/.lab", service=_S),
    Param("dashboard.sender", "", "", "name this dashboard signs its requests with (services keep a counter per "
          "sender); empty = dashboard@RIG", service=_S),
    Param("dashboard.allowed_hosts", "", "", "extra Host names the page may be reached by (localhost, 127.0.0.1, "
          "::1 and dashboard.host always; * = any): defends against DNS rebinding", service=_S),
    Param("dashboard.allowed_origins", "", "", "extra Origins whose pages may open the websocket, e.g. "
          "https://dash.lab.example:8443 (the page's own origin always may)", service=_S),
    Param("dashboard.trusted_proxies", "", "", "addresses/networks of proxies whose X-Forwarded-For names the "
          "browser's address (lockout and audit per source address)", service=_S),
]
