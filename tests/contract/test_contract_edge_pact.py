"""The edge client's consumer contract (pact-python v4), verified against the real service.

Consumer side: the REAL edge client produces the interactions. ``bucketfill-edge run`` (the
command line, with the simulated arm and camera) runs one closed-loop trial against pact's mock
service, once as deployed by default (no ``--model``) and once with ``--model``: the readiness
probe, the start-up access check (``GET /v1/models`` or ``GET /v1/models/{name}``), then
``decide-transition`` with each observed depth map and ``optimise-scoop`` once the stroke is
spent, each with the arm's state (``penetration_depth``, ``dragged_length``, m: the bundle's
fill model reads them, ``fill_inputs`` ``"proprio"``), all sent by
:class:`~bucketfill.client.loop.ServiceController` through
:class:`~bucketfill.client.service_client.ServiceClient`. ``ServiceClient.predict_fill`` (client
API, not called in a trial) adds the predict request. Requests are matched by shape (a depth map
of the bundle's H×W numbers, numbers where the loop's values vary); responses pin only the
fields the client reads. The mock fails the consumer side if the client sends anything else or
leaves an interaction unused.

Provider side: the written pact is replayed against ``bucketfill serve`` running under uvicorn on
127.0.0.1, with example requests the service accepts (a real depth map: the bundle encoder's
reconstruction of a training soil state). README.md lists the same fields under "What the edge
client relies on".
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from pact import Pact, Verifier, match
from service_fixtures import NAME, served

from bucketfill.client.cli import main as edge_main
from bucketfill.client.service_client import ServiceClient
from bucketfill.client.store import TrialStore
from bucketfill.core.decision import KEYS
from bucketfill.models.bundleset import ControllerBundle

pytestmark = pytest.mark.slow

CONSUMER = "bucketfill-edge"
PROVIDER = "bucketfill-service"
STATE = f"the bundle set {NAME!r} trained on simulator data is active"
#: The target fill factor (fraction) of the consumer's trials.
TARGET = 0.65
#: Example answers of the mock for the fields whose value the provider decides.
SCOOP_COST, DRAG_COST, MEAN, VARIANCE = 0.05, 0.04, 0.62, 0.004


@dataclass(frozen=True)
class Examples:
    """Example values taken from the session's real bundle set.

    ``depth_map`` (H, W) (m): the encoder's reconstruction of a training soil state;
    ``depth``, ``dragged`` (m): that training point's penetration depth and dragged length;
    ``action`` (3,) (m): the centre of the action bounds; ``drag_step`` (m); ``stroke`` (m): the
    remaining stroke of the example decision; ``version``: the bundle set's version;
    ``bounds`` (3, 2) (m): the action bounds.
    """

    depth_map: list[list[float]]
    depth: float
    dragged: float
    action: list[float]
    drag_step: float
    stroke: float
    version: str
    bounds: list[list[float]]


def examples_of(bundle: ControllerBundle) -> Examples:
    """Example request and answer values the real service accepts for ``bundle``."""
    X = np.asarray(bundle.fill_model.train_X, dtype=float)
    row = X[len(X) // 2]
    state = row[: bundle.n_soil]
    (dm,) = bundle.encoder.inverse_transform(state[None, :])
    assert bundle.proprio_names == ["depth", "dragged"], bundle.fill_inputs
    depth, dragged = row[bundle.n_soil:bundle.n_soil + 2]
    return Examples(
        depth_map=np.round(dm, 6).tolist(),
        depth=round(float(depth), 6),
        dragged=round(float(dragged), 6),
        action=[round(float(v), 6) for v in bundle.action_bounds.mean(axis=1)],
        drag_step=float(bundle.drag_step),
        stroke=2 * float(bundle.drag_step),
        version=bundle.version,
        bounds=np.asarray(bundle.action_bounds, dtype=float).tolist(),
    )


def depth_map_matcher(example: list[list[float]]) -> Any:
    """Any depth map of exactly the example's H rows of W numbers (the bundle's shape)."""
    h, w = len(example), len(example[0])
    return match.like([match.like(row, min=w, max=w) for row in example], min=h, max=h)


def arm_matchers(ex: Examples) -> dict[str, Any]:
    """The arm's state as the dig loop sends it: any numbers (the trial's penetration depth and
    the length dragged so far vary), the example values those of a training point."""
    return {"penetration_depth": match.number(ex.depth),
            "dragged_length": match.number(ex.dragged)}


def _soil_body(ex: Examples, model: str | None, **fields: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"depth_map": depth_map_matcher(ex.depth_map), **arm_matchers(ex),
                            **fields}
    if model is not None:
        body["model"] = model
    return body


def _answers(ex: Examples) -> tuple[dict[str, Any], dict[str, Any]]:
    """The decide-transition and optimise-scoop answers: only the fields the client reads."""
    action = match.like(ex.action, min=3, max=3)
    model = {"version": match.str(ex.version)}
    decide = {
        # the mock says "drag", so the consumer's trial drags until its stroke is spent and then
        # asks optimise-scoop; the provider may answer either
        "decision": match.regex("drag", regex="^(scoop|drag)$"),
        "scoop": {"action": action},
        "scoop_cost": match.number(SCOOP_COST),
        "drag_step": match.number(ex.drag_step),
        "drag_options": match.each_like(
            {"length": match.number(ex.drag_step), "cost": match.number(DRAG_COST)}, min=1
        ),
        "model": model,
    }
    scoop = {
        "action": action,
        "mean": match.number(MEAN),
        "variance": match.number(VARIANCE),
        "status": match.regex("converged", regex="^(converged|max_iter|failed)$"),
        "model": model,
    }
    return decide, scoop


def _get(pact: Pact, description: str, path: str, answer: Any = None) -> None:
    # the readiness probe reads only the status code, but the client parses every 2xx answer as
    # JSON: a JSON object
    (
        pact.upon_receiving(description)
        .given(STATE)
        .with_request("GET", path)
        .will_respond_with(200)
        .with_body({} if answer is None else answer, content_type="application/json")
    )


def _model_facts(ex: Examples, shape: tuple[int, int]) -> dict[str, Any]:
    """The fields of a model description that the start-up check reads (the model's drag step
    and depth-map shape, the service's limits on samples and drag options)."""
    return {
        "name": match.str(NAME),
        "drag_step": match.number(ex.drag_step),
        "depth_map_shape": [match.integer(shape[0]), match.integer(shape[1])],
        "limits": {"max_samples": match.integer(256), "max_drag_options": match.integer(64)},
        "action_bounds": [[match.number(lo), match.number(hi)] for lo, hi in ex.bounds],
    }


def _post(pact: Pact, description: str, path: str, body: Any, answer: Any) -> None:
    (
        pact.upon_receiving(description)
        .given(STATE)
        .with_request("POST", path)
        .with_body(body, content_type="application/json")
        .will_respond_with(200)
        .with_body(answer, content_type="application/json")
    )


def edge_pact(ex: Examples) -> Pact:
    """The edge client's expectations of the service (no traffic yet)."""
    pact = Pact(CONSUMER, PROVIDER).with_specification("V4")
    decide, scoop = _answers(ex)
    stroke = match.number(ex.stroke)
    target = match.number(TARGET)
    shape = (len(ex.depth_map), len(ex.depth_map[0]))
    facts = _model_facts(ex, shape)
    _get(pact, "a readiness probe", "/readyz")
    _get(pact, "an access check of the active models", "/v1/models",
         {"models": match.each_like(facts, min=1)})
    _get(pact, "an access check of a named model", f"/v1/models/{NAME}", facts)
    for model, of in ((None, ""), (NAME, " of a named model")):
        _post(pact, f"a transition decision{of}", "/v1/decide-transition",
              _soil_body(ex, model, target_fill=target, remaining_stroke=stroke), decide)
        _post(pact, f"an optimal scoop request{of}", "/v1/optimise-scoop",
              _soil_body(ex, model, target_fill=target), scoop)
    predict_body = {"fill": [{"depth_map": depth_map_matcher(ex.depth_map), **arm_matchers(ex),
                              "action": match.like(ex.action, min=3, max=3)}]}
    predict_answer = {"fill": match.each_like(
        {"mean": match.number(MEAN), "variance": match.number(VARIANCE)}, min=1, max=1)}
    _post(pact, "a fill prediction", "/v1/predict", predict_body, predict_answer)
    return pact


@dataclass(frozen=True)
class ConsumerRun:
    """What the edge client did against the mock: the CLI exit codes per ``--model`` setting,
    the logged trials (status, steps' decision records) and the predict answer."""

    exit_codes: dict[str | None, int]
    trials: dict[str | None, list[tuple[str, list[dict[str, Any]]]]]
    predicted: tuple[float, float]


def _edge_trial(url: str, log: Path, model: str | None) -> tuple[int, list[Any]]:
    argv = ["run", "--service", url, "--target", str(TARGET), "--log", str(log),
            "--trials", "1", "--seed", "0", "--no-progress", "--fallback", "stop"]
    if model is not None:
        argv += ["--model", model]
    code = edge_main(argv)
    with TrialStore(log) as store:
        trials = [(t.status, [s.decision for s in store.steps(t.id) if s.decision is not None])
                  for t in store.trials()]
    return code, trials


def run_consumer(ex: Examples, out_dir: Path, work: Path) -> tuple[Path, ConsumerRun]:
    """Run the real edge client against pact's mock service; write the pact file."""
    pact = edge_pact(ex)
    codes: dict[str | None, int] = {}
    trials: dict[str | None, list[Any]] = {}
    with pact.serve() as mock:
        url = str(mock.url).rstrip("/")
        for model, log in ((None, work / "default.sqlite"), (NAME, work / "named.sqlite")):
            codes[model], trials[model] = _edge_trial(url, log, model)
        with ServiceClient(url) as client:
            (fill,) = client.predict_fill([ex.action], depth_maps=[np.array(ex.depth_map)],
                                          penetration_depths=[ex.depth],
                                          dragged_lengths=[ex.dragged])
    pact.write_file(out_dir, overwrite=True)
    (path,) = out_dir.glob("*.json")
    return path, ConsumerRun(codes, trials, (fill.mean, fill.variance))


@pytest.fixture(scope="module")
def examples(contract_bundle: ControllerBundle) -> Examples:
    return examples_of(contract_bundle)


@pytest.fixture(scope="module")
def consumer(examples: Examples,
             tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ConsumerRun]:
    return run_consumer(examples, tmp_path_factory.mktemp("pacts"),
                        tmp_path_factory.mktemp("edge-logs"))


def test_edge_cli_trials_run_to_the_end_against_the_pact(consumer: tuple[Path, ConsumerRun]):
    _, run = consumer
    assert run.exit_codes == {None: 0, NAME: 0}
    for model in (None, NAME):
        ((status, _),) = run.trials[model]
        assert status == "ok"


def test_edge_trial_drags_on_the_answers_then_asks_for_the_scoop(
    consumer: tuple[Path, ConsumerRun], examples: Examples
):
    _, run = consumer
    for model in (None, NAME):
        ((_, decisions),) = run.trials[model]
        endpoints = [d["endpoint"] for d in decisions]
        assert len(endpoints) >= 2
        assert set(endpoints[:-1]) == {"decide-transition"}
        assert endpoints[-1] == "optimise-scoop"
        assert [d["decision"] for d in decisions[:-1]] == ["drag"] * (len(decisions) - 1)
        assert decisions[-1]["action"] == pytest.approx(examples.action)
        assert {d["model_version"] for d in decisions} == {examples.version}
        assert [(o["length"], o["cost"]) for o in decisions[0]["drag_options"]] == [
            (examples.drag_step, DRAG_COST)]
        assert all(set(KEYS) <= set(d) for d in decisions)  # the one decision record


def test_edge_client_reads_the_predicted_fill(consumer: tuple[Path, ConsumerRun]):
    _, run = consumer
    assert run.predicted == (MEAN, VARIANCE)


def test_edge_pact_holds_every_request_of_the_edge_client(consumer: tuple[Path, ConsumerRun]):
    path, _ = consumer
    pact = json.loads(path.read_text())
    assert (pact["consumer"]["name"], pact["provider"]["name"]) == (CONSUMER, PROVIDER)
    requests = sorted(
        (i["request"]["method"], i["request"]["path"], "model" in i["request"].get("body", {})
         .get("content", {}))
        for i in pact["interactions"]
    )
    assert requests == [
        ("GET", "/readyz", False),
        ("GET", "/v1/models", False),
        ("GET", f"/v1/models/{NAME}", False),
        ("POST", "/v1/decide-transition", False),
        ("POST", "/v1/decide-transition", True),
        ("POST", "/v1/optimise-scoop", False),
        ("POST", "/v1/optimise-scoop", True),
        ("POST", "/v1/predict", False),
    ]


def test_edge_pact_sends_depth_maps_of_the_bundle_shape(
    consumer: tuple[Path, ConsumerRun], contract_bundle: ControllerBundle
):
    path, _ = consumer
    pact = json.loads(path.read_text())
    for i in pact["interactions"]:
        if i["request"]["method"] != "POST":
            continue
        content = i["request"]["body"]["content"]
        soil = content["fill"][0] if "fill" in content else content
        assert "soil_state" not in soil
        assert np.asarray(soil["depth_map"]).shape == contract_bundle.depth_map_shape


def test_edge_pact_sends_the_arm_state_with_every_fill_request(
    consumer: tuple[Path, ConsumerRun], contract_bundle: ControllerBundle
):
    """The bundle's fill model reads the arm's state, so the service refuses (422) a fill,
    scoop or decision request without ``penetration_depth`` and ``dragged_length``."""
    path, _ = consumer
    assert contract_bundle.fill_inputs == "proprio"
    pact = json.loads(path.read_text())
    lacking = []
    for i in pact["interactions"]:
        if i["request"]["method"] != "POST":
            continue
        content = i["request"]["body"]["content"]
        for item in content.get("fill", [content]):
            missing = [k for k in ("penetration_depth", "dragged_length") if k not in item]
            if missing:
                lacking.append((i["request"]["path"], missing))
            else:
                assert all(isinstance(item[k], int | float) and item[k] >= 0
                           for k in ("penetration_depth", "dragged_length")), item
    assert lacking == [], f"requests of the edge client without the arm's state: {lacking}"


def test_real_service_honours_edge_pact(consumer: tuple[Path, ConsumerRun],
                                        contract_bundle_root: Path):
    path, _ = consumer
    states: list[str] = []

    with served(contract_bundle_root) as (url, _proc):

        def on_state(state: str, action: str, parameters: dict[str, Any] | None = None) -> None:
            # the one provider state: the named bundle set is active, as readiness reports
            if state == STATE and action == "setup":
                ready = httpx.get(f"{url}/readyz", timeout=5.0).json()
                if NAME not in {m.get("name") for m in ready.get("models", [])}:
                    raise RuntimeError(f"provider state {state!r} does not hold: {ready}")
            states.append(state)

        verifier = (
            Verifier(PROVIDER, host="127.0.0.1")
            .add_transport(url=url)
            .add_source(path)
            .state_handler(on_state, teardown=False)
        )
        verifier.verify()
    assert states.count(STATE) == 8
