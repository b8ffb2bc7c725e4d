"""The edge client's consumer contract (pact-python v4), verified against the real service.

Consumer side: the requests the edge client makes (readiness probe, decide-transition,
optimise-scoop, predict) and only the fields it reads, written as a pact file. Provider side:
the pact is replayed against ``bucketfill serve`` running under uvicorn on 127.0.0.1.
README.md lists the same fields under "What the edge client relies on".
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from pact import Pact, Verifier, match
from service_fixtures import served

from bucketfill.models.bundleset import ControllerBundle

pytestmark = pytest.mark.slow

CONSUMER = "bucketfill-edge"
PROVIDER = "bucketfill-service"
STATE = "a controller bundle set trained on simulator data is active"


class EdgeCalls:
    """What the edge client asks the service, reading only the fields it uses."""

    def __init__(self, base_url: str) -> None:
        self.http = httpx.Client(base_url=base_url, timeout=5.0)

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200

    def decide(self, soil: list[float], target: float, stroke: float) -> dict[str, Any]:
        body = {"soil_state": soil, "target_fill": target, "remaining_stroke": stroke}
        data = self.http.post("/v1/decide-transition", json=body).json()
        return {
            "decision": data["decision"],
            "action": data["scoop"]["action"],
            "scoop_cost": data["scoop_cost"],
            "drag_step": data["drag_step"],
            "drag_costs": [(o["length"], o["cost"]) for o in data["drag_options"]],
            "model_version": data["model"]["version"],
        }

    def optimise(self, soil: list[float], target: float) -> dict[str, Any]:
        body = {"soil_state": soil, "target_fill": target}
        data = self.http.post("/v1/optimise-scoop", json=body).json()
        return {
            "action": data["action"],
            "mean": data["mean"],
            "variance": data["variance"],
            "status": data["status"],
            "model_version": data["model"]["version"],
        }

    def predict(self, soil: list[float], action: list[float]) -> dict[str, Any]:
        body = {"fill": [{"soil_state": soil, "action": action}]}
        data = self.http.post("/v1/predict", json=body).json()
        return {"mean": data["fill"][0]["mean"], "variance": data["fill"][0]["variance"]}


def _inputs(bundle: ControllerBundle) -> tuple[list[float], list[float], float]:
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    n_s = len(bundle.soil_names)
    soil = [round(float(v), 6) for v in X[len(X) // 2, :n_s]]
    action = [round(float(v), 6) for v in np.asarray(bundle.action_bounds).mean(axis=1)]
    return soil, action, 2 * float(bundle.drag_step)


def write_edge_pact(bundle: ControllerBundle, out_dir: Path) -> Path:
    """Run the consumer side against pact's mock service and write the pact file."""
    soil, action, stroke = _inputs(bundle)
    pact = Pact(CONSUMER, PROVIDER).with_specification("V4")
    model = {"version": match.str("v0001")}
    number = match.number
    (
        pact.upon_receiving("a readiness probe")
        .given(STATE)
        .with_request("GET", "/readyz")
        .will_respond_with(200)
    )
    (
        pact.upon_receiving("a transition decision")
        .given(STATE)
        .with_request("POST", "/v1/decide-transition")
        .with_body(
            {"soil_state": soil, "target_fill": 0.65, "remaining_stroke": stroke},
            content_type="application/json",
        )
        .will_respond_with(200)
        .with_body(
            {
                "decision": match.regex("scoop", regex="^(scoop|drag)$"),
                "scoop": {"action": match.like([0.005, 0.02, 0.03], min=3, max=3)},
                "scoop_cost": number(0.01),
                "drag_step": number(0.05),
                "drag_options": match.each_like(
                    {"length": number(0.05), "cost": number(0.01)}, min=1
                ),
                "model": model,
            },
            content_type="application/json",
        )
    )
    (
        pact.upon_receiving("an optimal scoop request")
        .given(STATE)
        .with_request("POST", "/v1/optimise-scoop")
        .with_body({"soil_state": soil, "target_fill": 0.65}, content_type="application/json")
        .will_respond_with(200)
        .with_body(
            {
                "action": match.like([0.005, 0.02, 0.03], min=3, max=3),
                "mean": number(0.6),
                "variance": number(0.01),
                "status": match.regex("converged", regex="^(converged|max_iter|failed)$"),
                "model": model,
            },
            content_type="application/json",
        )
    )
    (
        pact.upon_receiving("a fill prediction")
        .given(STATE)
        .with_request("POST", "/v1/predict")
        .with_body(
            {"fill": [{"soil_state": soil, "action": action}]}, content_type="application/json"
        )
        .will_respond_with(200)
        .with_body(
            {"fill": match.each_like({"mean": number(0.6), "variance": number(0.01)}, min=1)},
            content_type="application/json",
        )
    )
    with pact.serve() as mock:
        edge = EdgeCalls(str(mock.url))
        assert edge.ready()
        decision = edge.decide(soil, 0.65, stroke)
        assert decision["decision"] in ("scoop", "drag") and len(decision["action"]) == 3
        scoop = edge.optimise(soil, 0.65)
        assert scoop["status"] in ("converged", "max_iter", "failed")
        assert edge.predict(soil, action)["variance"] >= 0
    pact.write_file(out_dir, overwrite=True)
    (path,) = out_dir.glob("*.json")
    return path


@pytest.fixture(scope="module")
def pact_file(contract_bundle: ControllerBundle, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_edge_pact(contract_bundle, tmp_path_factory.mktemp("pacts"))


def test_edge_pact_holds_the_four_interactions(pact_file: Path):
    pact = json.loads(pact_file.read_text())
    assert (pact["consumer"]["name"], pact["provider"]["name"]) == (CONSUMER, PROVIDER)
    paths = sorted(i["request"]["path"] for i in pact["interactions"])
    assert paths == ["/readyz", "/v1/decide-transition", "/v1/optimise-scoop", "/v1/predict"]


def test_real_service_honours_edge_pact(pact_file: Path, contract_bundle_root: Path):
    states: list[str] = []

    with served(contract_bundle_root) as (url, _proc):

        def on_state(state: str, action: str, parameters: dict[str, Any] | None = None) -> None:
            # the one provider state: a bundle set is active, which the readiness answer says
            if state == STATE and action == "setup":
                ready = httpx.get(f"{url}/readyz", timeout=5.0).json()
                if not ready.get("models"):
                    raise RuntimeError(f"provider state {state!r} does not hold: {ready}")
            states.append(state)

        verifier = (
            Verifier(PROVIDER, host="127.0.0.1")
            .add_transport(url=url)
            .add_source(pact_file)
            .state_handler(on_state, teardown=False)
        )
        verifier.verify()
    assert STATE in states
