"""ONNX export: graphs check out, onnxruntime matches torch, the robots reproduce the team.

Real onnx / onnxruntime sessions, real (small) distillers and GATv2 policies, and a real
MAPPO checkpoint for the CLI. Runtime about 20 s on a loaded 2-core machine.
"""

from __future__ import annotations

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
        token_dim=5,
    )
    model = Distiller(config).eval()
    with torch.no_grad():
        model.initial_state.normal_()
    return model


def _policy(cond_dim: int, seed: int = 0, **gnn) -> TeamPolicy:
    torch.manual_seed(seed)
    policy = TeamPolicy(OBS_DIM, cond_dim, GNNConfig(hidden=16, head_hidden=(16,), **gnn))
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
        MANIFEST_FILE,
    }
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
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
    robots = [OnnxRobot(folder, max_neighbours=N + 2) for _ in range(N)]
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
    [(0, {}), (24, {"film": False}), (24, {"film": False, "cond_hidden": 0})],
    ids=["unconditioned", "concat", "concat-raw"],
)
def test_every_policy_variant_exports_and_decomposes(tmp_path, cond_dim, gnn):
    result = export_onnx(_distiller(), _policy(cond_dim, **gnn), tmp_path)
    assert max(result.max_abs_diff.values()) <= 1e-5
    assert result.decomposition_diff <= 1e-5
    assert result.manifest["policy"]["conditioning"] == (
        "none" if cond_dim == 0 else "gru hidden state"
    )


def test_gru_only_export_with_token_encoder_matches_torch(tmp_path):
    model = _distiller("tokens")
    result = export_onnx(model, None, tmp_path, ExportConfig(check_token_length=9))
    assert set(result.max_abs_diff) == {"command", "gru_step"}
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
    trace = [robot.subtask]
    for event in word:
        bits = np.zeros(len(robot.events), np.float32)
        bits[robot.events.index(event)] = 1.0
        robot.step(bits)
        trace.append(robot.subtask)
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
    assert set(report["files"]) >= {"robot_update.onnx", "robot_act.onnx", MANIFEST_FILE}
    assert max(report["max_abs_diff"].values()) <= 1e-5
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert manifest["source"]["policy"] == str(policy_checkpoint)
    # A policy folder as MODEL exports its own GRU and policy, identically.
    assert main(["export", str(policy_checkpoint), "--onnx", "-o", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / MANIFEST_FILE).read_text())
    assert again["graphs"]["robot_act"]["sha256"] == manifest["graphs"]["robot_act"]["sha256"]
    assert "robot_act.onnx" in capsys.readouterr().out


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
