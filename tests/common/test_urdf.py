"""The URDF loaded in pybullet puts every Fig. 1 point where LegModel.forward does (issue 2)."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as pb
import pytest

from services.common.leg_model import LegModel, LegParams, rot_to_quat
from services.common.leg_model import rot_y
from services.common.urdf import leg_urdf, link_indices, urdf_transforms, write_leg_urdf


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@pytest.fixture
def client():
    cid = pb.connect(pb.DIRECT)
    yield cid
    pb.disconnect(cid)


# Non-default mountings too, so a sign or order slip in the rpy cannot hide behind zeros.
PARAM_SETS = [
    LegParams(),
    LegParams(thigh_length_m=0.41, shank_length_m=0.46, ankle_height_m=0.07, heel_back_m=0.05,
              toe_forward_m=0.19, imu_offset_m=(0.04, -0.02, -0.12), imu_rpy_deg=(10.0, -20.0, 35.0),
              lidar_offset_m=(0.08, 0.01, -0.33), lidar_rpy_deg=(-5.0, -25.0, 12.0)),
]


NAMES = ["knee", "ankle", "heel", "toe", "imu", "lidar"]
LINK_OF = {"knee": "shank", "ankle": "foot", "heel": "heel", "toe": "toe", "imu": "imu", "lidar": "lidar"}


def _random_poses(rng, n):
    for _ in range(n):
        yield rng.uniform(-1, 1, 3), _random_rotation(rng), rng.uniform(0, 2.0), rng.uniform(-0.5, 0.45)


@pytest.mark.parametrize("params", PARAM_SETS)
def test_urdf_text_matches_leg_model_to_1e9(params):
    """The URDF's own transforms, composed in double precision, are LegModel's to 1e-9 m."""
    tf = urdf_transforms(leg_urdf(params))
    model = LegModel(params)
    worst = 0.0
    for hip, R, knee, ankle in _random_poses(np.random.default_rng(3), 300):
        def joint_rot(link, angle):
            axis = tf[link][3]
            # URDF revolute: rotation by `angle` about `axis` (here ±y).
            return rot_y(angle * axis[1])
        frames = {"thigh": (hip, R)}
        angles = {"shank": knee, "foot": ankle}
        for link in ["shank", "foot", "heel", "toe", "imu", "lidar"]:
            parent, xyz, Ro, _ = tf[link]
            pp, pR = frames[parent]
            Rl = pR @ Ro @ (joint_rot(link, angles[link]) if link in angles else np.eye(3))
            frames[link] = (pp + pR @ xyz, Rl)
        ref = model.forward(hip[None], R[None], np.array([knee]), np.array([ankle]))
        for n in NAMES:
            worst = max(worst, np.linalg.norm(frames[LINK_OF[n]][0] - ref[n][0]))
        assert np.allclose(-frames["lidar"][1][:, 2], ref["beam"][0], atol=1e-12)
    assert worst < 1e-9, f"worst point error {worst:.3e} m"


# pybullet keeps a link's local inertial frame (and so getLinkState's link-frame
# fields [4], [5]) in single precision, but the world centre of mass (field [0])
# in double.  Every Fig. 1 point is a point link whose inertia sits at its own
# origin, so its world position is the URDF frame exactly.
POINT_LINK = {"knee": "knee_point", "ankle": "ankle_point", "heel": "heel", "toe": "toe", "imu": "imu",
              "lidar": "lidar"}
ORIENTATION_TOL = 2e-6  # link orientations only exist in single precision in pybullet


@pytest.mark.parametrize("params", PARAM_SETS)
def test_link_frames_in_pybullet_match_leg_model(client, tmp_path, params):
    path = write_leg_urdf(params, directory=str(tmp_path))
    body = pb.loadURDF(path, useFixedBase=True, physicsClientId=client)
    idx = link_indices(body, client)
    model = LegModel(params)
    names = NAMES
    worst = 0.0
    for hip, R, knee, ankle in _random_poses(np.random.default_rng(7), 200):
        w, x, y, z = rot_to_quat(R)
        pb.resetBasePositionAndOrientation(body, hip.tolist(), [x, y, z, w], physicsClientId=client)
        pb.resetJointState(body, idx['shank'], knee, physicsClientId=client)
        pb.resetJointState(body, idx['foot'], ankle, physicsClientId=client)
        ref = model.forward(hip[None], R[None], np.array([knee]), np.array([ankle]))
        states = pb.getLinkStates(body, [idx[POINT_LINK[n]] for n in names],
                                  computeForwardKinematics=1, physicsClientId=client)
        for n, st in zip(names, states):
            worst = max(worst, np.linalg.norm(np.array(st[0]) - ref[n][0]))
        # The beam is the lidar link's −z axis.
        Rl = np.array(pb.getMatrixFromQuaternion(states[names.index("lidar")][5])).reshape(3, 3)
        assert np.allclose(-Rl[:, 2], ref["beam"][0], atol=ORIENTATION_TOL)
        # The IMU link's orientation is R_OI = R_thigh R_TI, the EKF's state.
        Ri = np.array(pb.getMatrixFromQuaternion(states[names.index("imu")][5])).reshape(3, 3)
        assert np.allclose(Ri, R @ model.R_TI, atol=ORIENTATION_TOL)
    assert worst < 1e-9, f"worst point error {worst:.3e} m"


def test_joint_signs_are_flexion_and_dorsiflexion(client, tmp_path):
    """Positive knee moves the ankle backwards; positive ankle lifts the toe (independent of LegModel)."""
    body = pb.loadURDF(write_leg_urdf(directory=str(tmp_path)), useFixedBase=True, physicsClientId=client)
    idx = link_indices(body, client)
    toe, ankle_link = idx["toe"], idx["foot"]
    KNEE_JOINT, ANKLE_JOINT = idx["shank"], idx["foot"]

    def pos(link):
        return np.array(pb.getLinkState(body, link, computeForwardKinematics=1, physicsClientId=client)[4])

    a0, t0 = pos(ankle_link), pos(toe)
    pb.resetJointState(body, KNEE_JOINT, 0.3, physicsClientId=client)
    assert pos(ankle_link)[0] < a0[0] - 0.1
    pb.resetJointState(body, KNEE_JOINT, 0.0, physicsClientId=client)
    pb.resetJointState(body, ANKLE_JOINT, 0.2, physicsClientId=client)
    assert pos(toe)[2] > t0[2] + 0.02


def test_urdf_is_well_formed_and_sole_spans_heel_to_toe():
    p = LegParams()
    root = ET.fromstring(leg_urdf(p))
    caps = root.findall("./link[@name='foot']/collision/geometry/capsule")
    assert len(caps) == 1
    assert float(caps[0].get("length")) == pytest.approx(p.heel_back_m + p.toe_forward_m)
    joints = {j.get("name"): j for j in root.findall("joint")}
    assert joints["ankle"].find("axis").get("xyz") == "0 -1 0"
    assert joints["knee"].find("axis").get("xyz") == "0 1 0"


def test_write_leg_urdf_makes_a_file(tmp_path):
    path = write_leg_urdf(directory=str(tmp_path))
    assert os.path.getsize(path) > 500
