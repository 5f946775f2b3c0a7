"""deploy/k8s: every manifest against the Kubernetes OpenAPI schemas, and the wiring between them."""

from __future__ import annotations

import copy
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from service.settings import Settings

K8S = Path(__file__).resolve().parents[2] / "deploy" / "k8s"
# the oldest release with the preStop `sleep` action enabled by default, and the newest shipped
VERSIONS = ("1.30.0", "1.37.0")


def manifests() -> dict[str, dict]:
    """Every resource under deploy/k8s, by kind."""
    docs = [d for p in sorted(K8S.glob("*.yaml")) for d in yaml.safe_load_all(p.read_text()) if d]
    return {d["kind"]: d for d in docs}


def container(res: dict[str, dict]) -> dict:
    (c,) = res["Deployment"]["spec"]["template"]["spec"]["containers"]
    return c


@pytest.mark.parametrize("version", VERSIONS)
def test_every_manifest_is_valid_against_the_strict_schema(version: str) -> None:
    res = manifests()
    assert set(res) == {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "ConfigMap"}
    for doc in res.values():
        kubernetes_validate.validate(doc, version, strict=True)


def test_strict_schema_rejects_a_misspelt_field() -> None:
    """Negative control: the validator does look inside the pod spec."""
    bad = copy.deepcopy(manifests()["Deployment"])
    bad["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGet"]["pathh"] = "/x"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, VERSIONS[-1], strict=True)


def test_probes_gpu_and_token_secret() -> None:
    c = container(manifests())
    assert c["readinessProbe"]["httpGet"]["path"] == "/v2/health/ready"
    assert c["livenessProbe"]["httpGet"]["path"] == "/v2/health/live"
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert c["resources"]["requests"]["memory"] and c["resources"]["limits"]["memory"]
    (token,) = [e for e in c["env"] if e["name"] == "PLANS_API_TOKEN"]
    ref = token["valueFrom"]["secretKeyRef"]
    assert (ref["name"], ref["key"]) == ("plans-api-token", "token") and not ref.get("optional", False)
    readme = (K8S.parent / "README.md").read_text()
    assert "kubectl create secret generic plans-api-token --from-literal=token=" in readme


def test_selectors_ports_and_targets_agree() -> None:
    res = manifests()
    labels = res["Deployment"]["spec"]["template"]["metadata"]["labels"]
    for kind in ("Deployment", "PodDisruptionBudget"):
        assert res[kind]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert res["Service"]["spec"]["selector"].items() <= labels.items()
    ports = {p["name"]: p["containerPort"] for p in container(res)["ports"]}
    svc_ports = {p["name"]: p for p in res["Service"]["spec"]["ports"]}
    assert all(p["targetPort"] in ports for p in svc_ports.values())
    assert (
        ports[svc_ports["http"]["targetPort"]] == 8000
        and ports[svc_ports["grpc"]["targetPort"]] == Settings.model_fields["grpc_port"].default
    )
    target = res["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", res["Deployment"]["metadata"]["name"])
    assert container(res)["envFrom"][0]["configMapRef"]["name"] == res["ConfigMap"]["metadata"]["name"]
    assert res["HorizontalPodAutoscaler"]["spec"]["minReplicas"] > res["PodDisruptionBudget"]["spec"]["minAvailable"]


def test_configmap_is_accepted_by_the_service_settings(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Each key names a Settings field and its value passes the service's own validation."""
    data = manifests()["ConfigMap"]["data"]
    fields = {f"PLANS_{name.upper()}" for name in Settings.model_fields}
    assert set(data) <= fields, set(data) - fields
    for key, value in data.items():
        monkeypatch.setenv(key, value)
    s = Settings(model_dir=tmp_path)
    assert s.models == data["PLANS_MODELS"].split(",") and s.max_batch_size == int(data["PLANS_MAX_BATCH_SIZE"])


def test_pod_runs_as_the_image_user() -> None:
    """The pod's user is the Dockerfile's numeric USER, so runAsNonRoot can be checked by the kubelet."""
    pod = manifests()["Deployment"]["spec"]["template"]["spec"]
    dockerfile = (K8S.parents[1] / "Dockerfile").read_text().splitlines()
    (user,) = [line.split()[1] for line in dockerfile if line.startswith("USER ")]
    assert user == f"{pod['securityContext']['runAsUser']}:{pod['securityContext']['runAsGroup']}"
    assert pod["securityContext"]["runAsNonRoot"] is True


def test_the_keda_example_scales_the_deployment_on_the_queued_gauge() -> None:
    """deploy/keda/scaledobject.yaml: it targets the Deployment these manifests define and queries a gauge the
    service exports (the name as service.metrics registers it), within the HPA's replica range."""
    from service.metrics import Metrics

    scaled = yaml.safe_load((K8S.parent / "keda" / "scaledobject.yaml").read_text())
    res = manifests()
    assert (scaled["apiVersion"], scaled["kind"]) == ("keda.sh/v1alpha1", "ScaledObject")
    target = scaled["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", res["Deployment"]["metadata"]["name"])
    (trigger,) = scaled["spec"]["triggers"]
    assert trigger["type"] == "prometheus" and "plans_queued_requests" in trigger["metadata"]["query"]
    assert Metrics(["wote"], 60.0).queued._name == "plans_queued_requests"
    hpa = res["HorizontalPodAutoscaler"]["spec"]
    assert (scaled["spec"]["minReplicaCount"], scaled["spec"]["maxReplicaCount"]) == (
        hpa["minReplicas"],
        hpa["maxReplicas"],
    )
