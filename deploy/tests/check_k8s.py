"""Offline checks of deploy/k8s (no cluster here): every manifest validates
strictly against the Kubernetes API schemas (kubernetes-validate), the
embedded experiment config and Prometheus rules equal the files they copy,
the embedded Prometheus config passes `promtool check config`, and every
scrape annotation names a port the pod declares.

Usage: python check_k8s.py REPO_ROOT   (exit status 0 when all hold)
"""
import pathlib
import subprocess
import sys
import tempfile

import kubernetes_validate
import yaml

root = pathlib.Path(sys.argv[1])
k8s = root / "deploy" / "k8s"
version = kubernetes_validate.latest_version()
docs = []
for f in sorted(k8s.glob("*.yaml")):
    for d in yaml.safe_load_all(f.read_text()):
        if d:
            kubernetes_validate.validate(d, version, strict=True)
            docs.append((f.name, d))
kinds = sorted({d["kind"] for _, d in docs})
assert {"StatefulSet", "Deployment", "Service", "ConfigMap", "Namespace"} <= set(kinds), kinds
print(f"{len(docs)} resources valid against Kubernetes {version}: {', '.join(kinds)}")

def one(kind, name):
    found = [d for _, d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, (kind, name, len(found))
    return found[0]

exp = one("ConfigMap", "safepicking-experiment")["data"]["experiment.toml"]
assert exp == (root / "config" / "train.toml").read_text(), \
    "01-config.yaml's experiment.toml differs from config/train.toml"
prom = one("ConfigMap", "prometheus")["data"]
assert prom["rules.yml"] == (root / "deploy" / "prometheus" / "rules.yml").read_text(), \
    "50-prometheus.yaml's rules.yml differs from deploy/prometheus/rules.yml"
with tempfile.TemporaryDirectory() as t:
    (pathlib.Path(t) / "prometheus.yml").write_text(prom["prometheus.yml"])
    (pathlib.Path(t) / "rules.yml").write_text(prom["rules.yml"])
    r = subprocess.run(["promtool", "check", "config", f"{t}/prometheus.yml"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
print("embedded config and rules equal their sources; promtool accepts the Prometheus config")

# The StatefulSet keeps the replay checkpoints; the learner is one replica.
replay = one("StatefulSet", "replay")
assert replay["spec"]["volumeClaimTemplates"], "replay has no persistent volume"
learner = one("Deployment", "learner")
assert learner["spec"]["replicas"] == 1 and learner["spec"]["strategy"]["type"] == "Recreate"
assert one("Deployment", "actor")["spec"]["replicas"] >= 1

scraped = 0
for _, d in docs:
    if d["kind"] not in ("Deployment", "StatefulSet"):
        continue
    tpl = d["spec"]["template"]
    ann = tpl["metadata"].get("annotations", {})
    if ann.get("prometheus.io/scrape") != "true":
        continue
    ports = {p["containerPort"] for c in tpl["spec"]["containers"] for p in c.get("ports", [])}
    assert int(ann["prometheus.io/port"]) in ports, (d["metadata"]["name"], ann, ports)
    scraped += 1
assert scraped == 5, scraped
print(f"{scraped} workloads annotated for scraping on ports they declare")
