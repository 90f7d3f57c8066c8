"""Configuration keys of ``swingsafe up`` (the lab supervisor)."""
from services.common.config import Param

ALL_SERVICES = "acquisition,estimation,prediction,planning,recorder,dashboard"

PARAMS = [
    Param("lab.router_port", 7447, "", "TCP port of the embedded zenoh router (127.0.0.1 only)", 1024, 65535),
    Param("lab.security", "none", "", "embedded router: none = plain tcp on loopback; lab = the lab configuration "
          "(TLS, user/password, ACL; secrets provisioned under lab.state_dir)", choices=("none", "lab")),
    Param("lab.state_dir", "recordings/.lab", "", "where up keeps the passcode, the lab secret, logs and "
          "the child configurations (created 0700)"),
    Param("lab.services", ALL_SERVICES, "", "comma-separated services up starts, each as its own process"),
    Param("lab.rigs", "", "", "comma-separated rigs (e.g. sim0,sim1): acquisition, estimation, prediction and "
          "planning run once per rig, the recorder records every rig, the dashboard offers them; empty = bus.rig"),
    Param("lab.backoff_initial_s", 0.5, "s", "restart delay after a first crash (doubles per crash in a row)",
          0.05, 30.0),
    Param("lab.backoff_max_s", 10.0, "s", "longest restart delay", 0.1, 300.0),
    Param("lab.stable_after_s", 10.0, "s", "a service up this long has its backoff reset", 0.5, 3600.0),
    Param("lab.stop_timeout_s", 3.0, "s", "Ctrl-C: everything is stopped within this time", 0.5, 30.0),
    Param("lab.status_hz", 2.0, "Hz", "rate of the supervisor's status/lab heartbeat", 0.5, 20.0),
    Param("lab.control_nice", -10, "", "nice value of the control path (router, acquisition, estimation, "
          "prediction, planning), for the process and its session's autogroup; lowering it needs "
          "CAP_SYS_NICE, without it the default applies", -20, 19),
    Param("lab.background_nice", 0, "", "nice value of the recorder, the dashboard and the first-start GP "
          "training (a starved subscriber holds up the router: reliable topics block when a subscriber "
          "falls behind)", -20, 19),
    Param("lab.rt_priority", 0, "", "SCHED_FIFO priority of the control processes, every thread (0 = off; "
          "needs CAP_SYS_NICE). Keeps the loop within milliseconds under heavy load; the lab then takes "
          "what it needs of the CPU before anything else: for a machine that runs the lab only", 0, 99),
    Param("lab.router_listen", "", "", "the embedded router's listen endpoint when another computer joins (e.g. "
          "tcp/0.0.0.0:7447 for an Open Source Leg on the clinic network); empty = tcp/127.0.0.1:lab.router_port"),
    Param("lab.join", "", "", "join another lab's router instead of starting one (the leg's computer: "
          "tcp/CLINIC-PC:7447); up then starts only lab.services there"),
    Param("lab.acquisition_python", "", "", "python of the acquisition child (an Open Source Leg's environment, "
          ".venv-osl/bin/python); empty = this one"),
    Param("lab.gp_model", "", "", "GP model for the prediction service; empty = recordings/.lab/gp-default "
          "(trained on first start when the commands exist)"),
]
