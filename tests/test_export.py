"""ONNX export: graphs check out, onnxruntime matches torch, the robots reproduce the team.

Real onnx / onnxruntime sessions, real (small) distillers and GATv2 policies, and a real
MAPPO checkpoint for the CLI; the numpy onboard runtime against torch and onnxruntime.
Runtime about 30 s on a loaded 2-core machine.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from safetensors.numpy import load as load_numpy  # noqa: E402
from teamdfa.automata.library import load_library  # noqa: E402
from teamdfa.extract.checkpoint import save_model  # noqa: E402
from teamdfa.extract.compile import compile_dfa  # noqa: E402
from teamdfa.extract.model import Distiller, DistillerConfig  # noqa: E402
from teamdfa.policies.export import (  # noqa: E402
    MANIFEST_FILE,
    ExportConfig,
    ExportError,
    OnnxRobot,
    export_onnx,
    robot_modules,
    session_options,
    tensor_digest,
)
from teamdfa.policies.gnn import GNNConfig, TeamPolicy  # noqa: E402
from teamdfa.policies.onboard import (  # noqa: E402
    WEIGHTS_FILE,
    OnboardConfig,
    OnboardError,
    OnboardRobot,
)
from teamdfa.verify.cli import main  # noqa: E402

torch.set_num_threads(1)
EVENTS = ("Blue", "Switch", "Flag lost", "Goal", "No event")
OBS_DIM = 9


def _distiller(encoder: str = "mlp", seed: int = 0) -> Distiller:
    torch.manual_seed(seed)
    config = DistillerConfig(
        events=EVENTS,
        subtasks=("find", "carry", "goal"),
        embed_dim=12,
        hidden=24,
        command_hidden=(16,),
        command_dim=6,
        command_encoder=encoder,
        token_dim=6,
    )
    model = Distiller(config).eval()
    with torch.no_grad():
        model.initial_state.normal_()
    return model


def _policy(cond_dim: int, seed: int = 0, **gnn) -> TeamPolicy:
    torch.manual_seed(seed)
    policy = TeamPolicy(OBS_DIM, cond_dim, GNNConfig(**{"hidden": 16, "head_hidden": (16,), **gnn}))
    with torch.no_grad():  # undo the 0.01 initial scaling, so differences are visible
        policy.actor_net.head[-1].weight.normal_()
        policy.actor_net.head[-1].bias.normal_()
    return policy.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    model, policy = _distiller(), _policy(24)
    folder = tmp_path_factory.mktemp("onnx")
    return model, policy, export_onnx(model, policy, folder), folder


def _session(folder, name):
    return ort.InferenceSession(str(folder / f"{name}.onnx"), session_options(ort))


def test_export_writes_checked_graphs_and_a_manifest_that_describes_them(exported):
    model, _, result, folder = exported
    assert set(result.files) == {
        "command.onnx",
        "gru_step.onnx",
        "robot_update.onnx",
        "robot_act.onnx",
        WEIGHTS_FILE,
        MANIFEST_FILE,
    }
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    weights = load_numpy((folder / WEIGHTS_FILE).read_bytes())
    assert manifest["weights"]["file"] == WEIGHTS_FILE
    assert manifest["weights"]["sha256"] == result.files[WEIGHTS_FILE]
    assert manifest["weights"]["tensors"] == sorted(weights)
    assert {"gru.weight_hh_l0", "initial_state", "actor_net.head.2.bias"} <= set(weights)
    assert not any(name.startswith("critic_net.") for name in weights)
    assert result.max_abs_diff["onboard"] <= 1e-5
    assert manifest["schema"] == "teamdfa.onnx/1" and manifest["opset"] >= 17
    assert manifest["gru"]["events"] == list(EVENTS)
    assert manifest["gru"]["subtasks"] == ["find", "carry", "goal"]
    assert manifest["gru"]["weights_sha256"] == tensor_digest(model.state_dict())
    assert manifest["policy"]["obs_dim"] == OBS_DIM and manifest["policy"]["node_dim"] == 16
    for name, graph in manifest["graphs"].items():
        proto = onnx.load(str(folder / graph["file"]))
        onnx.checker.check_model(proto, full_check=True)
        assert proto.opset_import[0].version == manifest["opset"]
        declared = [(io["name"], io["shape"]) for io in graph["inputs"]]
        actual = [
            (i.name, [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim])
            for i in proto.graph.input
        ]
        assert declared == actual, name
        assert [o.name for o in proto.graph.output] == [io["name"] for io in graph["outputs"]]
        import hashlib

        digest = hashlib.sha256((folder / graph["file"]).read_bytes()).hexdigest()
        assert digest == graph["sha256"] == result.files[graph["file"]]
    assert max(result.max_abs_diff.values()) <= 1e-5
    assert result.decomposition_diff is not None and result.decomposition_diff <= 1e-5


def test_onnxruntime_matches_torch_on_fresh_random_inputs(exported):
    model, policy, _, folder = exported
    modules = robot_modules(model.float(), policy)
    rng = np.random.default_rng(123)
    B, K = 5, 4
    inputs = {
        "hidden": rng.uniform(-1, 1, (B, 24)),
        "events": (rng.random((B, len(EVENTS))) < 0.3).astype(float),
        "projected": rng.normal(size=(B, 6)),
        "obs": rng.normal(size=(B, OBS_DIM)),
    }
    inputs = {k: v.astype(np.float32) for k, v in inputs.items()}
    tensors = {k: torch.as_tensor(v) for k, v in inputs.items()}
    with torch.no_grad():
        want_step = modules["gru_step"](tensors["hidden"], tensors["events"], tensors["projected"])
        want_update = modules["robot_update"](*tensors.values())
    got_step = _session(folder, "gru_step").run(None, {k: inputs[k] for k in list(inputs)[:3]})
    got_update = _session(folder, "robot_update").run(None, inputs)
    for want, got in zip((*want_step, *want_update), (*got_step, *got_update), strict=True):
        assert want.shape == got.shape
        assert np.abs(want.numpy() - got).max() <= 1e-5
    # The GRU step really is the distiller's GRU (not merely self-consistent).
    with torch.no_grad():
        logits, hidden = model.float()(
            tensors["events"][:, None], None, tensors["hidden"], projected=tensors["projected"]
        )
    assert np.abs(hidden[:, 0].numpy() - got_step[0]).max() <= 1e-5
    assert np.abs(logits[:, 0].numpy() - got_step[1]).max() <= 1e-5
    embedding = rng.normal(size=(B, 12)).astype(np.float32)
    with torch.no_grad():
        want_projected = model.float().encode_command(torch.as_tensor(embedding)).numpy()
    got_projected = _session(folder, "command").run(None, {"embedding": embedding})[0]
    assert np.abs(want_projected - got_projected).max() <= 1e-5
    node, message, position = got_update[2:]
    feeds = {
        "node": node,
        "message": message,
        "position": position,
        "neighbour_messages": rng.normal(size=(B, K, 16)).astype(np.float32),
        "neighbour_positions": rng.normal(size=(B, K, 2)).astype(np.float32),
        "neighbour_mask": (rng.random((B, K)) < 0.5).astype(np.float32),
    }
    with torch.no_grad():
        want = modules["robot_act"](*(torch.as_tensor(v) for v in feeds.values())).numpy()
    got = _session(folder, "robot_act").run(None, feeds)[0]
    assert np.abs(want - got).max() <= 1e-5 and np.abs(want).max() > 1e-2


@settings(max_examples=20, deadline=None)
@given(
    batch=st.integers(1, 4),
    neighbours=st.integers(0, 7),
    seed=st.integers(0, 2**16),
)
def test_robot_act_matches_torch_for_any_batch_neighbourhood_and_mask(
    exported, batch, neighbours, seed
):
    _, policy, _, folder = exported
    session = _ACT_SESSIONS.setdefault(str(folder), _session(folder, "robot_act"))
    act = robot_modules(_distiller(), policy)["robot_act"]
    rng = np.random.default_rng(seed)
    feeds = {
        "node": rng.uniform(-1, 1, (batch, 16)),
        "message": rng.normal(size=(batch, 16)),
        "position": rng.normal(size=(batch, 2)),
        "neighbour_messages": rng.normal(size=(batch, neighbours, 16)),
        "neighbour_positions": rng.normal(size=(batch, neighbours, 2)),
        "neighbour_mask": (rng.random((batch, neighbours)) < 0.5).astype(float),
    }
    feeds = {k: v.astype(np.float32) for k, v in feeds.items()}
    with torch.no_grad():
        want = act(*(torch.as_tensor(v) for v in feeds.values())).numpy()
    assert np.abs(want - session.run(None, feeds)[0]).max() <= 1e-5


_ACT_SESSIONS: dict = {}


def test_robots_on_their_own_graphs_compute_the_team_policy(exported):
    """Robot r: robot_update, broadcast, receive its neighbours' messages (padded and masked
    to the largest neighbourhood), robot_act == TeamPolicy.actor on the whole team."""
    model, policy, _, folder = exported
    update, act = _session(folder, "robot_update"), _session(folder, "robot_act")
    rng = np.random.default_rng(7)
    N = 6
    hidden = rng.uniform(-1, 1, (N, 24)).astype(np.float32)
    events = (rng.random((N, len(EVENTS))) < 0.3).astype(np.float32)
    projected = rng.normal(size=(N, 6)).astype(np.float32)
    obs = rng.normal(size=(N, OBS_DIM)).astype(np.float32)
    adjacency = rng.random((N, N)) < 0.4
    adjacency[2] = False  # robot 2 hears nobody
    outs = [
        update.run(None, {"hidden": hidden[[r]], "events": events[[r]],
                          "projected": projected[[r]], "obs": obs[[r]]})
        for r in range(N)
    ]  # fmt: skip
    new_hidden = np.concatenate([o[0] for o in outs])
    actions = []
    for r in range(N):
        near = [j for j in range(N) if adjacency[r, j] and j != r]
        pad = N - 1 - len(near)
        messages = np.concatenate([outs[j][3] for j in near] + [np.full((pad, 16), 9.0)])
        positions = np.concatenate([outs[j][4] for j in near] + [np.zeros((pad, 2))])
        mask = np.array([1.0] * len(near) + [0.0] * pad, np.float32)
        feeds = {
            "node": outs[r][2],
            "message": outs[r][3],
            "position": outs[r][4],
            "neighbour_messages": messages.astype(np.float32)[None],
            "neighbour_positions": positions.astype(np.float32)[None],
            "neighbour_mask": mask[None],
        }
        actions.append(act.run(None, feeds)[0][0])
    with torch.no_grad():
        want_hidden = model.float()(
            torch.as_tensor(events)[:, None], None, torch.as_tensor(hidden),
            projected=torch.as_tensor(projected),
        )[1][:, 0]  # fmt: skip
        team, _ = policy.actor(
            torch.as_tensor(obs)[None], want_hidden[None], torch.as_tensor(adjacency)[None]
        )
    assert np.abs(new_hidden - want_hidden.numpy()).max() <= 1e-5
    assert np.abs(np.stack(actions) - team[0].numpy()).max() <= 1e-5


def test_a_team_of_onboard_runtimes_computes_the_team_policy(exported):
    """OnnxRobot (bound buffers, padding to max_neighbours) over several loops: the GRU
    states follow the torch GRU and the actions equal TeamPolicy.actor."""
    model, policy, _, folder = exported
    model = model.float()
    N = 5
    robots = [OnnxRobot(folder, max_neighbours=N + 2, split_events=False) for _ in range(N)]
    rng = np.random.default_rng(11)
    embedding = rng.normal(size=(N, 12)).astype(np.float32)
    for robot, e in zip(robots, embedding, strict=True):
        robot.reset(robot.project(e))
    with torch.no_grad():
        projected = model.encode_command(torch.as_tensor(embedding))
        no_event = torch.zeros(N, 1, len(EVENTS))
        no_event[..., EVENTS.index("No event")] = 1.0
        state = model(no_event, None, projected=projected)[1][:, 0]
    assert np.abs(np.stack([r.hidden for r in robots]) - state.numpy()).max() <= 1e-5
    for _ in range(3):
        events = (rng.random((N, len(EVENTS))) < 0.3).astype(np.float32)
        obs = rng.normal(size=(N, OBS_DIM)).astype(np.float32)
        adjacency = rng.random((N, N)) < 0.5
        for r, robot in enumerate(robots):
            robot.step(events[r], obs[r])
        actions = []
        for r, robot in enumerate(robots):
            near = [j for j in range(N) if adjacency[r, j] and j != r]
            messages = np.array([robots[j].message for j in near]).reshape(len(near), 16)
            positions = np.array([robots[j].position for j in near]).reshape(len(near), 2)
            actions.append(robot.act(messages, positions))
        with torch.no_grad():
            state = model(torch.as_tensor(events)[:, None], None, state, projected=projected)[1]
            state = state[:, 0]
            team, _ = policy.actor(
                torch.as_tensor(obs)[None], state[None], torch.as_tensor(adjacency)[None]
            )
        assert np.abs(np.stack([r.hidden for r in robots]) - state.numpy()).max() <= 1e-5
        assert np.abs(np.stack(actions) - team[0].numpy()).max() <= 1e-5
    with pytest.raises(ExportError, match="max_neighbours"):
        robots[0].act(np.zeros((N + 3, 16)), np.zeros((N + 3, 2)))


@pytest.mark.parametrize(
    "cond_dim, gnn",
    [(0, {}), (24, {"film": False}), (24, {"film": False, "cond_hidden": 0}),
     (24, {"target_columns": (4, 6)})],
    ids=["unconditioned", "concat", "concat-raw", "pointer"],
)  # fmt: skip
def test_every_policy_variant_exports_and_decomposes(tmp_path, cond_dim, gnn):
    result = export_onnx(_distiller(), _policy(cond_dim, **gnn), tmp_path)
    assert max(result.max_abs_diff.values()) <= 1e-5
    assert result.decomposition_diff <= 1e-5
    pointer = result.manifest["policy"]["pointer_target_columns"]
    act_inputs = [i["name"] for i in result.manifest["graphs"]["robot_act"]["inputs"]]
    assert ("obs" in act_inputs) == bool(pointer) == ("target_columns" in gnn)
    assert result.manifest["policy"]["conditioning"] == (
        "none" if cond_dim == 0 else "gru hidden state"
    )


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
def test_gru_only_export_with_token_encoder_matches_torch(tmp_path, encoder):
    model = _distiller(encoder)
    result = export_onnx(model, None, tmp_path, ExportConfig(check_token_length=9))
    assert set(result.max_abs_diff) == {"command", "gru_step", "onboard"}
    assert max(result.max_abs_diff.values()) <= 1e-5
    rng = np.random.default_rng(0)
    embedding = rng.normal(size=(3, 12)).astype(np.float32)
    tokens = rng.normal(size=(3, 11, 12)).astype(np.float32)
    mask = np.arange(11)[None] < np.array([[11], [4], [1]])
    with torch.no_grad():
        want = model.float().encode_command(
            torch.as_tensor(embedding), torch.as_tensor(tokens), torch.as_tensor(mask)
        )
    got = _session(tmp_path, "command").run(
        None, {"embedding": embedding, "tokens": tokens, "token_mask": mask}
    )[0]
    assert np.abs(want.numpy() - got).max() <= 1e-5


def test_onboard_runtime_on_a_compiled_task_follows_the_automaton(tmp_path):
    """The numpy + onnxruntime robot decodes exactly the spec's sub-task trace."""
    task = load_library()["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, embed_dim=16)  # float64, exported in float32
    export_onnx(model, None, tmp_path)
    robot = OnnxRobot(tmp_path)
    robot.reset(robot.project(np.zeros(16)))
    word = ["Purple", "Flag lost", "Red", "Purple", "No event", "Switch", "Goal"]
    trace = _subtask_trace(robot, word)
    assert tuple(trace) == tuple(str(x) for x in task.dfa.run_labels(word))
    assert len(set(trace)) > 2
    with pytest.raises(ExportError, match="no policy"):
        robot.act(np.zeros((1, 4)), np.zeros((1, 2)))


def test_onboard_runtime_refuses_a_tampered_graph(tmp_path):
    export_onnx(_distiller(), None, tmp_path, ExportConfig(check=False))
    path = tmp_path / "gru_step.onnx"
    path.write_bytes(path.read_bytes() + b"\0")
    with pytest.raises(ExportError, match=r"gru_step\.onnx: sha256 differs"):
        OnnxRobot(tmp_path)


def test_bad_inputs_raise_one_clear_error(tmp_path):
    with pytest.raises(ExportError, match=r"size 7.*size 24"):
        export_onnx(_distiller(), _policy(7), tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    # The onnxruntime-vs-torch check can fail: float32 kernels differ in the last bits.
    with pytest.raises(ExportError, match=r"differs from torch by .* \(tolerance 1e-30\)"):
        export_onnx(_distiller(), None, tmp_path / "strict", ExportConfig(tolerance=1e-30))
    assert not (tmp_path / "strict").exists()
    with pytest.raises(ExportError, match="opset"):
        ExportConfig(opset=13)
    with pytest.raises(ExportError, match="exporter"):
        ExportConfig(exporter="tflite")
    with pytest.raises(ExportError, match="missing export manifest"):
        OnnxRobot(tmp_path / "nothing")
    if importlib.util.find_spec("onnxscript") is None:
        with pytest.raises(ExportError, match="needs onnxscript"):
            export_onnx(_distiller(), None, tmp_path, ExportConfig(exporter="dynamo"))


# ------------------------------------------------------------ numpy onboard runtime
def _team_loop(robots, events, obs, adjacency, feature_dim=16):
    """Every robot steps, broadcasts, then acts on its neighbours' messages."""
    for r, robot in enumerate(robots):
        robot.step(events[r], obs[r])
    actions = []
    for r, robot in enumerate(robots):
        near = [j for j in range(len(robots)) if adjacency[r, j] and j != r]
        messages = np.array([robots[j].message for j in near]).reshape(len(near), feature_dim)
        positions = np.array([robots[j].position for j in near]).reshape(len(near), 2)
        actions.append(robot.act(messages, positions))
    return np.stack(actions)


@pytest.mark.parametrize("n_robots", [1, 3, 6, 12])
def test_onboard_robots_compute_the_team_policy_at_every_team_size(exported, n_robots):
    """The numpy runtime, loaded from the export folder: GRU copies and actions equal the
    distiller's GRU and TeamPolicy.actor on the whole team, to 1e-5."""
    model, policy, _, folder = exported
    options = OnboardConfig(max_neighbours=n_robots, split_events=False)
    robots = [OnboardRobot.from_export(folder, options) for _ in range(n_robots)]
    rng = np.random.default_rng(n_robots)
    projected = rng.normal(size=(n_robots, 6)).astype(np.float32)
    for robot, command in zip(robots, projected, strict=True):
        robot.reset(command)
    P = torch.as_tensor(projected)
    with torch.no_grad():
        no_event = torch.zeros(n_robots, 1, len(EVENTS))
        no_event[..., EVENTS.index("No event")] = 1.0
        state = model.float()(no_event, None, projected=P)[1][:, 0]
    assert np.abs(np.stack([r.hidden for r in robots]) - state.numpy()).max() <= 1e-5
    for _ in range(3):
        events = (rng.random((n_robots, len(EVENTS))) < 0.3).astype(np.float32)
        obs = (rng.normal(size=(n_robots, OBS_DIM)) * 3).astype(np.float32)
        adjacency = rng.random((n_robots, n_robots)) < 0.6
        actions = _team_loop(robots, events, obs, adjacency)
        with torch.no_grad():
            logits, state = model(torch.as_tensor(events)[:, None], None, state, projected=P)
            state, logits = state[:, 0], logits[:, 0]
            team, _ = policy.actor(
                torch.as_tensor(obs)[None], state[None], torch.as_tensor(adjacency)[None]
            )
        assert np.abs(np.stack([r.hidden for r in robots]) - state.numpy()).max() <= 1e-5
        logits_np = np.stack([r.subtask_logits for r in robots])
        assert np.abs(logits_np - logits.numpy()).max() <= 1e-5
        assert np.abs(actions - team[0].numpy()).max() <= 1e-5
        assert float(team.abs().max()) > 1e-2  # not trivially equal
        assert [r.subtask for r in robots] == [model.config.subtasks[c] for c in logits.argmax(-1)]


@pytest.mark.parametrize(
    "cond_dim, gnn",
    [(0, {}), (24, {"film": False}), (24, {"film": False, "cond_hidden": 0}),
     (24, {"cond_hidden": 0}), (24, {"head_hidden": (16, 8, 4), "position_slice": (3, 5)}),
     (24, {"target_columns": (4, 6), "target_slowdown": 0.5}),
     (0, {"target_columns": (0, 4, 7), "film": False})],
    ids=["unconditioned", "concat", "concat-raw", "film-raw", "deep-head", "pointer",
         "pointer-unconditioned"],
)  # fmt: skip
def test_onboard_runtime_covers_every_policy_variant(cond_dim, gnn):
    model = _distiller(seed=3)
    policy = _policy(cond_dim, seed=4, **gnn)
    n_robots = 5
    robots = [
        OnboardRobot.from_torch(model, policy, OnboardConfig(split_events=False))
        for _ in range(n_robots)
    ]
    rng = np.random.default_rng(11)
    projected = rng.normal(size=(n_robots, 6)).astype(np.float32)
    for robot, command in zip(robots, projected, strict=True):
        robot.reset(command)
    P = torch.as_tensor(projected)
    with torch.no_grad():
        no_event = torch.zeros(n_robots, 1, len(EVENTS))
        no_event[..., -1] = 1.0
        state = model(no_event, None, projected=P)[1][:, 0]
    for _ in range(2):
        events = (rng.random((n_robots, len(EVENTS))) < 0.3).astype(np.float32)
        obs = rng.normal(size=(n_robots, OBS_DIM)).astype(np.float32)
        adjacency = rng.random((n_robots, n_robots)) < 0.5
        actions = _team_loop(robots, events, obs, adjacency)
        with torch.no_grad():
            state = model(torch.as_tensor(events)[:, None], None, state, projected=P)[1][:, 0]
            cond = state[None] if cond_dim else None
            team, _ = policy.actor(
                torch.as_tensor(obs)[None], cond, torch.as_tensor(adjacency)[None]
            )
        assert np.abs(actions - team[0].numpy()).max() <= 1e-5


@settings(max_examples=25, deadline=None)
@given(
    neighbours=st.integers(0, 9),
    scale=st.sampled_from([1.0, 30.0, 1e3, -1e3]),
    masked=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_onboard_attention_matches_the_exported_graph_for_any_neighbourhood(
    exported, neighbours, scale, masked, seed
):
    """Any neighbour count and mask, and scores far outside exp's range (the softmax's
    exact fallback): the numpy act equals torch's robot_act module (in float64, to float32
    rounding of the inputs' magnitude)."""
    model, policy, _, folder = exported
    robot = _ONBOARD.setdefault(str(folder), OnboardRobot.from_export(folder))
    act = robot_modules(model.float(), policy)["robot_act"].double()
    rng = np.random.default_rng(seed)
    robot.reset(rng.normal(size=6))
    robot.step(np.eye(len(EVENTS), dtype=np.float32)[1], rng.normal(size=OBS_DIM))
    messages = (rng.normal(size=(neighbours, 16)) * scale).astype(np.float32)
    positions = rng.normal(size=(neighbours, 2)).astype(np.float32)
    mask = (rng.random(neighbours) < 0.5).astype(np.float32) if masked else None
    got = robot.act(messages, positions, mask)
    inputs = (robot.node, robot.message, robot.position, messages, positions,
              np.ones(neighbours, np.float32) if mask is None else mask)  # fmt: skip
    with torch.no_grad():
        want = act(*(torch.as_tensor(v, dtype=torch.float64)[None] for v in inputs))[0].numpy()
    assert np.all(np.isfinite(got))
    magnitude = max(1.0, float(np.abs(want).max()), float(np.abs(messages).max(initial=0.0)))
    assert np.abs(got - want).max() <= 1e-5 * magnitude


_ONBOARD: dict = {}


@pytest.mark.parametrize("pointer", [False, True], ids=["mlp-head", "pointer-head"])
def test_onboard_and_onnx_robots_agree_step_by_step(exported, tmp_path, pointer):
    _, _, _, folder = exported
    if pointer:  # the pointer head's robot_act also reads the step's observation
        folder = export_onnx(_distiller(), _policy(24, target_columns=(4, 6)), tmp_path).directory
    onnx_robot = OnnxRobot(folder, max_neighbours=4, split_events=False)
    fast = OnboardRobot.from_export(folder, OnboardConfig(max_neighbours=4, split_events=False))
    rng = np.random.default_rng(5)
    projected = onnx_robot.project(rng.normal(size=12))
    onnx_robot.reset(projected)
    fast.reset(projected)
    for _ in range(5):
        events = (rng.random(len(EVENTS)) < 0.4).astype(np.float32)
        obs = rng.normal(size=OBS_DIM).astype(np.float32)
        assert np.abs(onnx_robot.step(events, obs) - fast.step(events, obs)).max() <= 1e-5
        assert np.abs(onnx_robot.message - fast.message).max() <= 1e-5
        assert np.array_equal(onnx_robot.position, fast.position)
        messages, positions = rng.normal(size=(3, 16)), rng.normal(size=(3, 2))
        want = onnx_robot.act(messages, positions)
        assert np.abs(want - fast.act(messages, positions)).max() <= 1e-5
        assert onnx_robot.subtask == fast.subtask


def test_onboard_gru_takes_any_encoding_of_its_input_as_the_torch_gru_does():
    """A one-hot steps by a row of the input table, any other input by the product: float32,
    float64, bool, int and list one-hots, a single bit that is not 1, no bit at all and a
    multi-hot (fed whole) and a strided view all step as the torch GRU on the same input."""
    model = _distiller(seed=6).float()
    robot = OnboardRobot.from_torch(model, config=OnboardConfig(split_events=False))
    projected = np.random.default_rng(3).normal(size=6).astype(np.float32)
    robot.reset(projected)
    P = torch.as_tensor(projected)[None]
    with torch.no_grad():
        no_event = torch.zeros(1, 1, len(EVENTS))
        no_event[..., EVENTS.index("No event")] = 1.0
        state = model(no_event, None, projected=P)[1][:, 0]
    one_hot = np.eye(len(EVENTS), dtype=np.float32)
    inputs = [one_hot[0], one_hot[1].astype(np.float64), one_hot[2].astype(bool),
              one_hot[3].astype(int).tolist(), 0.5 * one_hot[0], np.zeros(len(EVENTS)),
              one_hot[0] + one_hot[3], -one_hot[1], one_hot[:, 4]]  # fmt: skip
    for bits in inputs:
        robot.step(bits)
        with torch.no_grad():
            events = torch.as_tensor(np.asarray(bits, np.float32))[None, None]
            state = model(events, None, state, projected=P)[1][:, 0]
        assert np.abs(robot.hidden - state[0].numpy()).max() <= 1e-5
    assert float(state.abs().max()) > 1e-2  # not trivially equal


@pytest.mark.parametrize("levels", [0, 2])
def test_onboard_runtimes_step_multi_hot_events_as_the_simulated_team_does(tmp_path, levels):
    """Several events heard in one loop step the GRU once per event in alphabet order,
    exactly like teamdfa.policies.rollout.TeamReasoner (the GRU is trained on one-hot);
    with a quantized state (``state_levels``) every runtime rounds it the same way."""
    from teamdfa.policies.rollout import TeamReasoner

    model = _distiller(seed=5)
    if levels:
        model.config = dataclasses.replace(model.config, state_levels=levels)
        with torch.no_grad():
            model.gru.weight_ih_l0.mul_(4.0)  # states far from 0: a nontrivial grid
    export_onnx(model, None, tmp_path, ExportConfig(check=False))
    robots = [OnboardRobot.from_torch(model) for _ in range(3)] + [OnnxRobot(tmp_path)]
    robots.append(OnboardRobot.from_export(tmp_path))
    reasoner = TeamReasoner(model, EVENTS)
    rng = np.random.default_rng(2)
    projected = rng.normal(size=(3, 6)).astype(np.float32)
    for robot, command in zip(robots, [*projected, projected[0], projected[0]], strict=True):
        robot.reset(command)  # the OnnxRobot and the exported one are more robots 0
    reasoner.reset(torch.as_tensor(projected)[None])
    alone = np.zeros((1, 3, 3), dtype=bool)  # nobody hears anybody: own events only
    words = [[0, 1], [1, 2, 3], [4], [], [0, 3]]  # robot 0; robots 1, 2 shifted
    for word in words:
        events = np.zeros((1, 3, len(EVENTS)), dtype=bool)
        for r in range(3):
            events[0, r, [(e + r) % 4 for e in word]] = True
        state = reasoner.step(events, alone)[0].numpy()
        state = np.concatenate([state, state[:1], state[:1]])
        for r, robot in enumerate(robots):
            bits = events[0, r if r < 3 else 0].astype(np.float32)
            if not bits.any():
                bits[EVENTS.index("No event")] = 1.0
            robot.step(bits)
        assert np.abs(np.stack([r.hidden for r in robots]) - state).max() <= 1e-5
        if levels:
            assert np.array_equal(state * levels, np.round(state * levels))
            assert np.abs(state).max() >= 0.5
    if levels:
        return
    # ... which is not what one multi-hot step gives.
    raw = OnboardRobot.from_torch(model, config=OnboardConfig(split_events=False))
    split = OnboardRobot.from_torch(model)
    for robot in (raw, split):
        robot.reset(projected[0])
        robot.step(np.array([1, 1, 1, 0, 0], np.float32))
    assert np.abs(raw.hidden - split.hidden).max() > 1e-3


def test_onboard_runtime_on_a_compiled_task_follows_the_automaton_from_the_export(tmp_path):
    task = load_library()["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, embed_dim=16)  # float64, exported in float32
    result = export_onnx(model, None, tmp_path)
    assert result.max_abs_diff["onboard"] <= 1e-5
    robot = OnboardRobot.from_export(tmp_path)
    robot.reset(OnnxRobot(tmp_path).project(np.zeros(16)))
    word = ["Purple", "Flag lost", "Red", "Purple", "No event", "Switch", "Goal"]
    trace = _subtask_trace(robot, word)
    assert tuple(trace) == tuple(str(x) for x in task.dfa.run_labels(word))
    with pytest.raises(OnboardError, match="no policy"):
        robot.act(np.zeros((1, 4)), np.zeros((1, 2)))
    with pytest.raises(OnboardError, match="no policy"):
        robot.message  # noqa: B018


def test_onboard_runtime_refuses_bad_weights_and_inputs(exported, tmp_path):
    model, _, _, folder = exported
    with pytest.raises(OnboardError, match="missing export manifest"):
        OnboardRobot.from_export(tmp_path)
    export_onnx(_distiller(), None, tmp_path / "gru", ExportConfig(check=False))
    path = tmp_path / "gru" / WEIGHTS_FILE
    path.write_bytes(path.read_bytes()[:-1] + b"\0")
    with pytest.raises(OnboardError, match=r"robot_weights\.safetensors: sha256 differs"):
        OnboardRobot.from_export(tmp_path / "gru")
    with pytest.raises(OnboardError, match=r"size 7.*size 24"):
        OnboardRobot.from_torch(model, _policy(7))
    with pytest.raises(OnboardError, match="max_neighbours"):
        OnboardConfig(max_neighbours=-1)
    robot = OnboardRobot.from_export(folder, OnboardConfig(max_neighbours=2))
    with pytest.raises(OnboardError, match="reset"):
        robot.step(np.zeros(len(EVENTS)))
    with pytest.raises(OnboardError, match="projected command of size 5, expected 6"):
        robot.reset(np.zeros(5))
    robot.reset(np.zeros(6))
    with pytest.raises(OnboardError, match="before act"):
        robot.act(np.zeros((1, 16)), np.zeros((1, 2)))
    with pytest.raises(OnboardError, match="4 event bits, expected 5"):
        robot.step(np.zeros(4), np.zeros(OBS_DIM))
    with pytest.raises(OnboardError, match="observation of size 3, expected 9"):
        robot.step(np.eye(5)[0], np.zeros(3))
    robot.step(np.eye(5)[0], np.zeros(OBS_DIM))
    with pytest.raises(OnboardError, match="3 neighbours, but max_neighbours is 2"):
        robot.act(np.zeros((3, 16)), np.zeros((3, 2)))
    with pytest.raises(OnboardError, match=r"messages must be \(2, 16\)"):
        robot.act(np.zeros((2, 15)), np.zeros((2, 2)))
    with pytest.raises(OnboardError, match="2 neighbour messages but 1 positions"):
        robot.act(np.zeros((2, 16)), np.zeros((1, 2)))
    before = robot.act(np.ones((2, 16)), np.ones((2, 2)))  # still usable after errors
    assert np.array_equal(before, robot.act(np.ones((2, 16)), np.ones((2, 2))))


# ---------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def policy_checkpoint(tmp_path_factory):
    from teamdfa.policies.mappo import MAPPOConfig, train

    folder = tmp_path_factory.mktemp("policy")
    cfg = MAPPOConfig(
        scenario="retrieve_flag",
        tasks=("retrieve-flag/purple",),
        n_envs=2,
        rollout_steps=4,
        total_frames=8,
        n_minibatches=1,
        update_epochs=1,
        embedder="hashing",
        progress=False,
        threads=1,
        log_dir=str(folder),
        gnn=GNNConfig(hidden=16, head_hidden=(16,)),
    )
    train(cfg)
    return folder


def test_cli_exports_a_policy_checkpoint(policy_checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["export", str(policy_checkpoint / "gru"), "--policy", str(policy_checkpoint),
                 "--onnx", "-o", str(out), "--json"])  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["files"]) >= {"robot_update.onnx", "robot_act.onnx", MANIFEST_FILE,
                                    WEIGHTS_FILE}  # fmt: skip
    assert max(report["max_abs_diff"].values()) <= 1e-5 and "onboard" in report["max_abs_diff"]
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert manifest["source"]["policy"] == str(policy_checkpoint)
    # A policy folder as MODEL exports its own GRU and policy, identically.
    assert main(["export", str(policy_checkpoint), "--onnx", "-o", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / MANIFEST_FILE).read_text())
    assert again["graphs"]["robot_act"]["sha256"] == manifest["graphs"]["robot_act"]["sha256"]
    text = capsys.readouterr().out
    assert "robot_act.onnx" in text and "numpy onboard runtime vs torch" in text
    # The numpy runtime runs the real trained checkpoint's export.
    robot = OnboardRobot.from_export(tmp_path / "again")
    robot.reset(np.zeros(robot.command_dim))
    robot.step(np.eye(len(robot.events))[robot.no_event], np.zeros(robot.obs_dim))
    assert np.all(np.isfinite(robot.act(np.zeros((2, robot.node_dim)), np.ones((2, 2)))))


def test_cli_refuses_a_policy_trained_with_another_gru(policy_checkpoint, tmp_path, capsys):
    other = save_model(_distiller(), tmp_path / "other")
    code = main(["export", str(other), "--policy", str(policy_checkpoint), "--onnx",
                 "-o", str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "weights differ" in err and err.count("\n") == 1
    assert main(["export", str(other), "-o", str(tmp_path / "out")]) == 2
    assert "--onnx" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing"), "--onnx", "-o", str(tmp_path)]) == 2
    assert not (tmp_path / "out").exists()


def test_cli_module_does_not_import_torch_and_runs_as_a_subprocess(tmp_path):
    model = save_model(_distiller(), tmp_path / "model")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    probe = "import sys, teamdfa.policies.cli_export; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True, env=env).stdout.strip() == "False"  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "teamdfa.verify.cli", "export", str(model), "--onnx", "-o",
         str(tmp_path / "out")],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "gru_step.onnx" in done.stdout and (tmp_path / "out" / "gru_step.onnx").is_file()


def _subtask_trace(robot, word) -> list[str]:
    """The robot's decoded sub-task before and after each one-hot event of ``word``."""
    trace = [robot.subtask]
    for event in word:
        bits = np.zeros(len(robot.events), np.float32)
        bits[robot.events.index(event)] = 1.0
        robot.step(bits)
        trace.append(robot.subtask)
    return trace
