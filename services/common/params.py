"""Configuration keys of the shared pieces: the leg model, the bus and the runtime."""
from services.common.config import Param

PARAMS = [
    # leg model (Fig. 1); one set of numbers for the rig, EKF, planner and dashboard
    Param("leg.thigh_length_m", 0.43, "m", "hip-to-knee length", 0.25, 0.6),
    Param("leg.shank_length_m", 0.43, "m", "knee-to-ankle length", 0.25, 0.6),
    Param("leg.ankle_height_m", 0.08, "m", "ankle joint height above the sole", 0.03, 0.15),
    Param("leg.heel_back_m", 0.06, "m", "heel point behind the ankle", 0.02, 0.12),
    Param("leg.toe_forward_m", 0.17, "m", "toe point ahead of the ankle", 0.08, 0.25),
    Param("leg.imu_offset_m", [0.05, 0.0, -0.15], "m", "IMU origin in the thigh frame (x fwd, y left, z up)", -0.6, 0.6),
    Param("leg.imu_rpy_deg", [0.0, 0.0, 0.0], "deg", "IMU mounting roll, pitch, yaw in the thigh frame", -180, 180),
    Param("leg.lidar_offset_m", [0.07, 0.0, -0.30], "m", "LIDAR origin Lid0 in the thigh frame", -0.6, 0.6),
    Param("leg.lidar_rpy_deg", [0.0, -15.0, 0.0], "deg", "LIDAR mounting roll, pitch, yaw (beam is its -z; negative pitch tilts it forward)", -180, 180),
    # bus
    Param("bus.rig", "sim0", "", "rig name, the {rig} of every key expression", service="bus"),
    Param("bus.mode", "peer", "", "zenoh session mode", choices=("peer", "client")),
    Param("bus.connect", "", "", "comma-separated zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7447"),
    Param("bus.listen", "", "", "comma-separated zenoh endpoints to listen on"),
    Param("bus.config_file", "", "", "a zenoh JSON5 configuration file, applied before the keys above"),
    Param("bus.multicast_scouting", False, "", "zenoh multicast scouting (off: connect explicitly)"),
    # runtime
    Param("runtime.heartbeat_hz", 2.0, "Hz", "status heartbeat rate of every service", 0.5, 20.0),
    Param("runtime.stale_after_s", 1.0, "s", "a service whose heartbeat is older than this is shown dead", 0.2, 10.0),
]
