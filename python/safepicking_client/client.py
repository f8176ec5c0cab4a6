"""A thin typed wrapper over the generated stubs, taking numpy arrays."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import grpc
import numpy as np

from ._proto import policy_pb2, policy_pb2_grpc, replay_pb2

HEIGHTMAP = 128
MAX_OBJECTS = 8
EE_HISTORY = 5
POSE_DIM = 7


class PolicyError(RuntimeError):
    """A refused or failed call: `code` is the gRPC status code, `details` why."""

    def __init__(self, code: grpc.StatusCode, details: str):
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details


@dataclass
class Observation:
    """What the policy sees (units: metres; frames: see proto/replay.proto).

    heights: (128, 128) float32, height above the ground, rows along -y,
        columns along +x, centred at the grasp point.
    target_mask: (128, 128) 0/1, where the target is visible.
    objects: (8, 1 + C + 7) float32 rows: target flag, class one-hot,
        position minus the grasp xy, quaternion (x, y, z, w).
    object_mask: (8,) bool, rows holding an object.
    ee_history: (5, 7) float32 end-effector poses, newest last, zero-padded.
    grasp_xy: the grasp point (m).
    """

    heights: np.ndarray
    target_mask: np.ndarray
    objects: np.ndarray
    object_mask: np.ndarray
    ee_history: np.ndarray
    grasp_xy: tuple[float, float] = (0.0, 0.0)

    def to_proto(self) -> replay_pb2.Observation:
        h = np.ascontiguousarray(self.heights, dtype="<f4")
        m = np.ascontiguousarray(self.target_mask, dtype=np.uint8)
        o = np.ascontiguousarray(self.objects, dtype="<f4")
        if h.shape != (HEIGHTMAP, HEIGHTMAP) or m.shape != (HEIGHTMAP, HEIGHTMAP):
            raise ValueError(f"heights {h.shape} and target_mask {m.shape} must be (128, 128)")
        if o.ndim != 2 or o.shape[0] != MAX_OBJECTS or o.shape[1] < 1 + 1 + POSE_DIM:
            raise ValueError(f"objects {o.shape} must be (8, 1 + C + 7)")
        ee = np.ascontiguousarray(self.ee_history, dtype="<f4")
        if ee.shape != (EE_HISTORY, POSE_DIM):
            raise ValueError(f"ee_history {ee.shape} must be (5, 7)")
        om = np.ascontiguousarray(self.object_mask, dtype=np.uint8)
        if om.shape != (MAX_OBJECTS,):
            raise ValueError(f"object_mask {om.shape} must be (8,)")
        return replay_pb2.Observation(
            num_classes=o.shape[1] - 1 - POSE_DIM,
            grasp_x=float(self.grasp_xy[0]),
            grasp_y=float(self.grasp_xy[1]),
            heights=h.tobytes(),
            target_mask=m.tobytes(),
            objects=o.reshape(-1).tolist(),
            object_mask=om.tobytes(),
            ee_history=ee.reshape(-1).tolist(),
        )


@dataclass
class ActResult:
    action: int
    #: relative tool motion: translation (m) and rotation vector (rad), world axes
    motion: np.ndarray
    terminate: bool
    q_values: np.ndarray
    version: int


@dataclass
class PlanResult:
    #: tool pose at the grasp: x, y, z, qx, qy, qz, qw
    start: np.ndarray
    actions: list[int]
    #: (steps, 6) relative motions
    motions: np.ndarray
    #: (steps, 7) tool poses after each step
    tools: np.ndarray
    translation: float
    version: int
    steps: list = field(default_factory=list)


def _motion(m) -> np.ndarray:
    return np.array([m.x, m.y, m.z, m.rx, m.ry, m.rz])


def _pose(p) -> np.ndarray:
    return np.array([p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw])


class PolicyClient:
    """Blocking client. `address` is host:port; `token` the bearer token if
    the server wants one; `root_certificates` (PEM bytes) turns on TLS."""

    def __init__(
        self,
        address: str,
        token: Optional[str] = None,
        root_certificates: Optional[bytes] = None,
        timeout: float = 30.0,
    ):
        opts = [("grpc.max_receive_message_length", 64 << 20)]
        if root_certificates is None:
            self._channel = grpc.insecure_channel(address, options=opts)
        else:
            creds = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self._channel = grpc.secure_channel(address, creds, options=opts)
        self._stub = policy_pb2_grpc.PolicyStub(self._channel)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self._timeout = timeout

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method, request):
        try:
            return method(request, metadata=self._metadata, timeout=self._timeout)
        except grpc.RpcError as e:  # noqa: PERF203
            raise PolicyError(e.code(), e.details()) from None

    def act(
        self,
        obs: Observation,
        valid_actions: Sequence[int] = (),
        q_values: bool = True,
    ) -> ActResult:
        """The policy's choice for `obs` among `valid_actions` (all if empty)."""
        r = self._call(
            self._stub.Act,
            policy_pb2.ActRequest(
                observation=obs.to_proto(),
                valid_actions=list(valid_actions),
                return_q_values=q_values,
            ),
        )
        return ActResult(
            action=r.action,
            motion=_motion(r.motion),
            terminate=r.terminate,
            q_values=np.array(r.q_values, dtype=np.float32),
            version=r.version,
        )

    def plan(
        self,
        objects: Sequence[tuple[int, Sequence[float]]],
        target: int,
        grasp: Sequence[float],
        max_steps: int = 0,
    ) -> PlanResult:
        """Rolls the policy in the server's simulator from a scene: `objects`
        as (class index, pose x y z qx qy qz qw), the target's index, and the
        grasp point (m)."""
        req = policy_pb2.PlanRequest(
            objects=[
                policy_pb2.PlanObject(class_index=int(c), pose=policy_pb2.Pose(
                    x=p[0], y=p[1], z=p[2], qx=p[3], qy=p[4], qz=p[5], qw=p[6]))
                for c, p in objects
            ],
            target=int(target),
            grasp_x=float(grasp[0]),
            grasp_y=float(grasp[1]),
            grasp_z=float(grasp[2]),
            max_steps=int(max_steps),
        )
        r = self._call(self._stub.Plan, req)
        return PlanResult(
            start=_pose(r.start),
            actions=[s.action for s in r.steps],
            motions=np.array([_motion(s.motion) for s in r.steps]).reshape(-1, 6),
            tools=np.array([_pose(s.tool) for s in r.steps]).reshape(-1, 7),
            translation=r.translation,
            version=r.version,
            steps=list(r.steps),
        )

    def info(self) -> policy_pb2.InfoResponse:
        return self._call(self._stub.Info, policy_pb2.InfoRequest())
