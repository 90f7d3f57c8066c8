"""Child-process programs for the bus and runtime integration tests."""
import sys
import time

from schemas.messages import Joints
from services.common.bus import Bus, zenoh_config

import zenoh


def publish(endpoint: str, n: int) -> None:
    """Publish n Joints messages on sensors/joints once a subscriber is matched."""
    with Bus(zenoh.open(zenoh_config("client", connect=endpoint)), "sim0", "pub") as bus:
        pub = bus.publisher("sensors/joints")
        deadline = time.monotonic() + 10
        while not pub._pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        for i in range(n):
            pub.put(Joints(t=i * 1e-3, knee_deg=float(i), knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0))
        time.sleep(0.5)  # let the reliable queue flush before closing
        print("sent", n, flush=True)


def interleaved(endpoint: str, n: int) -> None:
    """n rounds of imu, lidar, joints, load (one publisher session, like the rig), with t = round."""
    from schemas.messages import Imu, Lidar, Load

    with Bus(zenoh.open(zenoh_config("client", connect=endpoint)), "sim0", "rig") as bus:
        pubs = [bus.publisher(t) for t in ("sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load")]
        deadline = time.monotonic() + 30
        while not all(p._pub.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.02)
        for i in range(n):
            t = i * 1e-3
            pubs[0].put(Imu(t=t, gyro=[0.0, 0.0, 0.0], accel=[0.0, 0.0, 9.81]))
            pubs[1].put(Lidar(t=t, range_m=0.5, valid=True))
            pubs[2].put(Joints(t=t, knee_deg=0.0, knee_vel_dps=0.0, ankle_deg=0.0, ankle_vel_dps=0.0))
            pubs[3].put(Load(t=t, force_n=[0.0, 0.0, 0.0]))
        time.sleep(0.5)
        print("sent", n, flush=True)


def garbage(endpoint: str, names: str, per_topic: int) -> None:
    """Put undecodable payloads on every topic, then one valid Joints message."""
    s = zenoh.open(zenoh_config("client", connect=endpoint))
    try:
        time.sleep(0.5)
        junk = [b"", b"\x00\xff\xfe", b"{not json", b'{"t": "x"}', b"[1,2,3]", b"null"]
        for name in names.split(","):
            for i in range(per_topic):
                s.put(f"swingsafe/sim0/{name}", junk[i % len(junk)])
        s.put("swingsafe/sim0/sensors/joints", b'{"t":1.0,"knee_deg":1,"knee_vel_dps":0,"ankle_deg":0,"ankle_vel_dps":0}')
        time.sleep(0.5)
    finally:
        s.close()


if __name__ == "__main__":
    {"publish": lambda: publish(sys.argv[2], int(sys.argv[3])),
     "interleaved": lambda: interleaved(sys.argv[2], int(sys.argv[3])),
     "garbage": lambda: garbage(sys.argv[2], sys.argv[3], int(sys.argv[4]))}[sys.argv[1]]()
