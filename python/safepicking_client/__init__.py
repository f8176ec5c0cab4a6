"""Python client of the SafePicking policy server (`safepicking serve`).

    from safepicking_client import PolicyClient, Observation
    client = PolicyClient("127.0.0.1:50061")
    choice = client.act(obs)             # obs: an Observation of numpy arrays
    print(choice.action, choice.motion, choice.q_values[:5])

The gRPC stubs in `_proto` are generated from the repository's proto/*.proto
by scripts/setup-python.sh.
"""

from .client import ActResult, Observation, PlanResult, PolicyClient, PolicyError

__all__ = ["ActResult", "Observation", "PlanResult", "PolicyClient", "PolicyError"]
