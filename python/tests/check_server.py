"""Checks the Python client against a running server (run by the Rust test
tests/policy_python.rs, which computed the expected Q-values by calling the
network directly): python check_server.py ADDRESS CASE.json"""

import json
import os
import sys

import grpc
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from safepicking_client import Observation, PolicyClient, PolicyError  # noqa: E402
from safepicking_client._proto import policy_pb2  # noqa: E402


def main() -> None:
    address, path = sys.argv[1], sys.argv[2]
    with open(path) as f:
        case = json.load(f)
    o = case["observation"]
    obs = Observation(
        heights=np.array(o["heights"], dtype=np.float32).reshape(128, 128),
        target_mask=np.array(o["target_mask"], dtype=np.uint8).reshape(128, 128),
        objects=np.array(o["objects"], dtype=np.float32).reshape(8, -1),
        object_mask=np.array(o["object_mask"], dtype=bool),
        ee_history=np.array(o["ee_history"], dtype=np.float32).reshape(5, 7),
        grasp_xy=tuple(o["grasp_xy"]),
    )
    want = np.array(case["q_values"], dtype=np.float32)
    with PolicyClient(address) as client:
        r = client.act(obs)
        assert r.q_values.shape == want.shape, (r.q_values.shape, want.shape)
        assert np.allclose(r.q_values, want, rtol=1e-5, atol=1e-6), np.abs(r.q_values - want).max()
        assert r.action == int(np.argmax(want)), (r.action, int(np.argmax(want)))
        assert r.action == case["action"]
        assert r.version == case["version"]
        # Valid actions restrict the choice.
        valid = [1, 2, 3]
        r2 = client.act(obs, valid_actions=valid, q_values=False)
        assert r2.action == valid[int(np.argmax(want[valid]))]
        assert r2.q_values.size == 0
        # Malformed requests: refused as INVALID_ARGUMENT with the field named.
        bad = obs.to_proto()
        bad.heights = bad.heights[:100]
        try:
            client._call(client._stub.Act, policy_pb2.ActRequest(observation=bad))
            raise AssertionError("short heights accepted")
        except PolicyError as e:
            assert e.code == grpc.StatusCode.INVALID_ARGUMENT, e
            assert "heights" in e.details, e.details
        try:
            client.act(obs, valid_actions=[100000])
            raise AssertionError("out-of-range action accepted")
        except PolicyError as e:
            assert e.code == grpc.StatusCode.INVALID_ARGUMENT and "valid_actions" in e.details, e
        # Shapes are checked on the client before sending.
        try:
            Observation(obs.heights[:10], obs.target_mask, obs.objects, obs.object_mask,
                        obs.ee_history).to_proto()
            raise AssertionError("bad shape accepted")
        except ValueError:
            pass
        info = client.info()
        assert info.model == case["model"] and info.num_actions == want.size
    print("python client: ok")


if __name__ == "__main__":
    main()
