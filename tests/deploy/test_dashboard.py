"""The Grafana dashboard: valid JSON on the provisioned datasource, querying metrics the service exports."""

from __future__ import annotations

import json
import re
from pathlib import Path

import msgpack
import yaml
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service import codec
from tests.helpers.tiny import TINY, make_inputs

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
PROMQL_WORDS = {"sum", "by", "rate", "histogram_quantile", "le", "label_values", "without", "avg", "max", "min"}


def dashboard() -> dict:
    return json.loads((DEPLOY / "grafana/dashboards/plans.json").read_text())


def queries(dash: dict) -> list[str]:
    """Every PromQL expression: panel targets and template variable queries."""
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    return exprs + [v["query"]["query"] for v in dash["templating"]["list"]]


def exported(client: TestClient) -> dict[str, set[str]]:
    """Sample names -> label names in the service's /metrics after one good and one bad request."""
    body = msgpack.packb(
        {"inputs": {k: codec.encode_tensor(v, codec.MSGPACK) for k, v in make_inputs(TINY["wote"]).items()}}
    )
    assert (
        client.post("/v1/models/wote/predict", content=body, headers={"Content-Type": codec.MSGPACK}).status_code == 200
    )
    assert (
        client.post("/v1/models/wote/predict", content=b"\xc1", headers={"Content-Type": codec.MSGPACK}).status_code
        == 400
    )
    text = client.get("/metrics").text
    names: dict[str, set[str]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            names.setdefault(sample.name, set()).update(sample.labels)
    return names


def test_panels_cover_latency_fps_batch_size_errors_on_the_provisioned_datasource() -> None:
    dash = dashboard()
    (source,) = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())["datasources"]
    titles = " ".join(p["title"].lower() for p in dash["panels"])
    for topic in ("latency", "fps", "batch size", "errors"):
        assert topic in titles, topic
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == source["uid"] and all(
            t["datasource"]["uid"] == source["uid"] for t in p["targets"]
        )
    ids = [p["id"] for p in dash["panels"]]
    assert len(set(ids)) == len(ids)


def test_every_query_names_metrics_and_labels_the_service_exports(client: TestClient) -> None:
    names = exported(client)
    for expr in queries(dashboard()):
        stripped = re.sub(r'"[^"]*"|\[[^\]]*\]|\$\w+', "", expr)  # label values, ranges, variables
        metrics = {w for w in re.findall(r"[a-zA-Z_:][\w:]*", stripped) if w.startswith("plans_")}
        assert metrics, expr
        for m in metrics:
            assert m in names, f"{m} (in {expr}) is not exported; have {sorted(names)}"
        labels = set(re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", expr)) | {
            w for g in re.findall(r"by \(([^)]*)\)", expr) for w in re.findall(r"\w+", g)
        }
        known = set().union(*(names[m] for m in metrics))
        assert labels <= known, f"{expr}: labels {labels - known} not on {metrics}"
