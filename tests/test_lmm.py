"""The LMM client against a real chat-completions server on 127.0.0.1.

The server (:class:`teamdfa.extract.testing.RecordedChatServer`) speaks the
OpenAI protocol over real sockets and serves scripted answers: valid specs,
malformed and truncated bodies, slow replies, 5xx/429 errors, invalid specs
that need a repair turn, and endless garbage.
"""

from __future__ import annotations

import json
import socket
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teamdfa.automata import DFA
from teamdfa.automata.spec import dumps_spec
from teamdfa.extract import prompts
from teamdfa.extract.lmm import (
    AnswerError,
    LMMClient,
    LMMConfig,
    LMMError,
    Scenario,
    answer_blocks,
    parse_commands,
    parse_decomposition,
)
from teamdfa.extract.testing import RecordedChatServer, Reply

EVENTS = ["No event", "Red", "Blue", "Switch", "Flag lost", "Goal"]
SUBTASKS = {
    "Find red flag": "Search the arena for the red flag.",
    "Find blue flag": "Search the arena for the blue flag.",
    "Bring flag to switch": "Carry the flag to the switch.",
    "Go to goal": "Drive into the goal region.",
    "Task complete": "Hold the final positions.",
}
SCENARIO = Scenario(
    name="retrieve_flag",
    events=EVENTS,
    subtasks=SUBTASKS,
    features={"n_robots": 3, "flags": {"red": [0.2, 0.8], "blue": [0.7, 0.1]}},
)
COMMAND = (
    "Bring the blue flag to the switch, then go to the goal; if the flag drops, find it again."
)

VALID = """Here is the automaton:
```yaml
format: teamdfa-spec/1
events: [Blue, Switch, Goal, Flag lost]
sequence:
  - {task: Find blue flag, until: Blue}
  - {task: Bring flag to switch, until: Switch}
  - {task: Go to goal, until: Goal}
  - {task: Task complete}
resets:
  - {on: Flag lost, from: [Bring flag to switch], to: Find blue flag}
```
"""
UNKNOWN_EVENT = VALID.replace("until: Blue}", "until: Bleu}").replace("[Blue,", "[Bleu,")
UNKNOWN_SUBTASK = VALID.replace("Go to goal", "Dance")
UNREACHABLE = """```yaml
format: teamdfa-spec/1
events: [Blue]
initial: Find blue flag
accepting: [Task complete]
states:
  Find blue flag: {on: {Blue: Find blue flag}}
  Task complete: {}
```"""
NONDETERMINISTIC = """```json
{"format": "teamdfa-spec/1", "events": ["Blue", "Red"], "initial": "Find blue flag",
 "accepting": ["Task complete"],
 "states": {"Find blue flag": {"on": {"Blue": "Task complete", "Blue": "Find red flag"}},
            "Find red flag": {}, "Task complete": {}}}
```"""


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch):
    # urllib honours proxy variables even for 127.0.0.1 unless no_proxy says otherwise.
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("TEAMDFA_LMM_API_KEY", raising=False)


@pytest.fixture
def server():
    with RecordedChatServer() as running:
        yield running


class Sleeps(list):
    """Records retry delays instead of sleeping."""

    def __call__(self, seconds: float) -> None:
        self.append(seconds)


def make_client(server, tmp_path, *, sleeps=None, **overrides) -> LMMClient:
    settings_ = {
        "base_url": server.base_url,
        "model": "test-model",
        "timeout_s": 5.0,
        "backoff_s": 0.01,
        "cache_dir": str(tmp_path / "cache"),
    }
    settings_.update(overrides)
    return LMMClient(LMMConfig(**settings_), sleep=sleeps if sleeps is not None else Sleeps())


# ---------------------------------------------------------------- decomposition
def test_valid_spec_is_parsed_aligned_and_described(server, tmp_path, monkeypatch):
    monkeypatch.setenv("TEAMDFA_LMM_API_KEY", "sk-test-123")
    server.add(Reply(VALID))
    result = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert result.attempts == 1 and result.errors == () and not result.cached
    assert result.dfa.events == tuple(EVENTS)
    assert result.dfa.accepts(["No event", "Blue", "Red", "Switch", "Goal"])
    assert not result.dfa.accepts(["Blue", "Flag lost", "Switch", "Goal"])
    assert result.dfa.run_labels(["Blue", "Flag lost"])[-1] == "Find blue flag"
    assert result.descriptions["Go to goal"] == SUBTASKS["Go to goal"]
    assert "Find blue flag" in result.spec_text
    (request,) = server.requests
    assert request.path == "/v1/chat/completions"
    assert request.headers["Authorization"] == "Bearer sk-test-123"
    assert request.body["model"] == "test-model" and request.body["temperature"] == 0.0
    user = request.messages[1]["content"]
    assert COMMAND in user and "- Flag lost" in user and "- Bring flag to switch" in user


@pytest.mark.parametrize(
    ("bad_answer", "expected"),
    [
        (UNKNOWN_EVENT, "'Bleu'"),
        (UNKNOWN_SUBTASK, "'Dance'"),
        (UNREACHABLE, "no accepting state is reachable"),
        (NONDETERMINISTIC, "two transitions on event 'Blue'"),
        ("```yaml\nevents: [Blue\nsequence: -\n```", "invalid YAML"),
        ("", "the answer is empty"),
        ("I cannot help with robots.", "a spec must be a mapping"),
    ],
)
def test_invalid_answer_is_repaired(server, tmp_path, bad_answer, expected):
    server.add(Reply(bad_answer), Reply(VALID))
    result = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert result.attempts == 2
    assert len(result.errors) == 1 and expected in result.errors[0]
    first, repair = server.requests
    sent = repair.messages
    assert sent[: len(first.messages)] == first.messages  # the conversation continues
    assert sent[-2] == {"role": "assistant", "content": bad_answer}
    assert sent[-1]["role"] == "user"
    assert sent[-1]["content"].startswith("Your answer was invalid:")
    assert expected in sent[-1]["content"] and sent[-1]["content"].endswith("spec only.")


def test_endless_garbage_ends_in_one_clear_error(server, tmp_path):
    server.add(*[Reply("}}} not a spec {{{")] * 10)
    client = make_client(server, tmp_path, max_repair_tries=2)
    with pytest.raises(LMMError) as caught:
        client.decompose(COMMAND, SCENARIO)
    message = str(caught.value)
    assert "no valid answer" in message and "after 3 tries" in message
    assert "test-model" in message and "\n" not in message
    assert caught.value.last_error and caught.value.last_error in message
    assert len(server.requests) == 3


def test_decompose_many_skips_invalid_answers_when_asked(server, tmp_path):
    server.add(Reply(VALID), *[Reply("nonsense")] * 2, Reply(VALID))
    client = make_client(server, tmp_path, max_repair_tries=1)
    items = [(COMMAND, SCENARIO), ("Find the red flag.", SCENARIO), ("Go to goal.", SCENARIO)]
    results, failures = client.decompose_many(items, skip_failures=True, progress=False)
    assert [r.command for r in results] == [COMMAND, "Go to goal."]
    assert failures[0][0] == "Find the red flag." and "after 2 tries" in failures[0][1]
    server.add(*[Reply("nonsense")] * 2)
    with pytest.raises(LMMError):
        client.decompose_many([("Find the green flag.", SCENARIO)], progress=False)


def test_cut_off_answer_says_so(server, tmp_path):
    server.add(Reply(VALID[:120], finish_reason="length"), Reply(VALID))
    result = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert "cut off" in result.errors[0]


# -------------------------------------------------------------------- transport
def test_truncated_body_is_retried(server, tmp_path):
    sleeps = Sleeps()
    server.add(Reply(VALID, truncate=True), Reply(VALID))
    result = make_client(server, tmp_path, sleeps=sleeps).decompose(COMMAND, SCENARIO)
    assert result.attempts == 1 and len(server.requests) == 2 and sleeps == [0.01]


def test_slow_reply_times_out_and_is_retried(server, tmp_path):
    server.add(Reply(VALID, delay_s=1.5), Reply(VALID))
    client = make_client(server, tmp_path, timeout_s=0.3)
    result = client.decompose(COMMAND, SCENARIO)
    assert result.attempts == 1 and client.requests_sent == 2


def test_server_error_then_success_backs_off_exponentially(server, tmp_path):
    sleeps = Sleeps()
    server.add(Reply("overloaded", status=500), Reply("busy", status=503), Reply(VALID))
    make_client(server, tmp_path, sleeps=sleeps, backoff_s=0.5).decompose(COMMAND, SCENARIO)
    assert sleeps == [0.5, 1.0]


def test_rate_limit_honours_retry_after(server, tmp_path):
    sleeps = Sleeps()
    server.add(Reply("slow down", status=429, headers={"Retry-After": "7"}), Reply(VALID))
    make_client(server, tmp_path, sleeps=sleeps).decompose(COMMAND, SCENARIO)
    assert sleeps == [7.0]
    sleeps.clear()
    server.add(Reply("slow down", status=429, headers={"Retry-After": "999"}), Reply(VALID))
    make_client(server, tmp_path, sleeps=sleeps, backoff_max_s=3.0, temperature=0.5).decompose(
        COMMAND, SCENARIO
    )
    assert sleeps == [3.0]


def test_non_json_body_is_retried(server, tmp_path):
    server.add(Reply(body=b"<html>502 bad gateway</html>"), Reply(VALID))
    assert make_client(server, tmp_path).decompose(COMMAND, SCENARIO).attempts == 1
    assert len(server.requests) == 2


def test_client_error_is_not_retried(server, tmp_path):
    server.add(Reply("invalid api key", status=401), Reply(VALID))
    with pytest.raises(LMMError) as caught:
        make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert caught.value.status == 401 and len(server.requests) == 1
    assert "HTTP 401" in str(caught.value) and "invalid api key" in str(caught.value)
    assert server.base_url in str(caught.value)


def test_retries_are_bounded(server, tmp_path):
    sleeps = Sleeps()
    server.add(*[Reply("down", status=503)] * 5)
    with pytest.raises(LMMError, match=r"gave up after 3 attempts; last problem: HTTP 503"):
        make_client(server, tmp_path, sleeps=sleeps, max_retries=2).decompose(COMMAND, SCENARIO)
    assert len(server.requests) == 3 and sleeps == [0.01, 0.02]


def test_unreachable_server_is_a_clear_error(tmp_path):
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = LMMConfig(
        base_url=f"http://127.0.0.1:{port}/v1", model="m", max_retries=1, backoff_s=0.0,
        cache_dir=str(tmp_path),
    )  # fmt: skip
    with pytest.raises(LMMError, match="gave up after 2 attempts; last problem: cannot connect"):
        LMMClient(config).decompose(COMMAND, SCENARIO)


def test_response_without_choices_is_a_protocol_error(server, tmp_path):
    server.add(Reply(body=json.dumps({"object": "list", "data": []}).encode()))
    with pytest.raises(LMMError, match="not a chat-completions response"):
        make_client(server, tmp_path).decompose(COMMAND, SCENARIO)


# ------------------------------------------------------------------------ cache
def test_second_call_is_served_from_cache(server, tmp_path):
    server.add(Reply(UNKNOWN_EVENT), Reply(VALID))
    first = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert len(server.requests) == 2
    again = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    assert len(server.requests) == 2  # the server was not contacted
    assert again.cached and not first.cached
    assert again.dfa == first.dfa and again.errors == first.errors and again.attempts == 2


def test_offline_mode_replays_the_cache_and_fails_clearly_on_a_miss(server, tmp_path):
    server.add(Reply(VALID))
    online = make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    server.close()
    offline = LMMClient(
        LMMConfig(
            base_url="http://127.0.0.1:9/v1",
            model="test-model",
            offline=True,
            cache_dir=str(tmp_path / "cache"),
        )
    )
    assert offline.decompose(COMMAND, SCENARIO).dfa == online.dfa
    assert offline.requests_sent == 0
    with pytest.raises(LMMError, match="offline mode: no cached answer for model 'test-model'"):
        offline.decompose("Find the red flag.", SCENARIO)


@pytest.mark.parametrize(
    "change", [{"model": "other-model"}, {"temperature": 0.7}, {"max_tokens": 99}]
)
def test_cache_key_covers_model_and_sampling(server, tmp_path, change):
    server.add(Reply(VALID), Reply(VALID))
    make_client(server, tmp_path).decompose(COMMAND, SCENARIO)
    make_client(server, tmp_path, **change).decompose(COMMAND, SCENARIO)
    assert len(server.requests) == 2


def test_cache_entries_are_json_and_unreadable_ones_are_misses(server, tmp_path):
    server.add(Reply(VALID), Reply(VALID))
    client = make_client(server, tmp_path)
    client.decompose(COMMAND, SCENARIO)
    (entry,) = (tmp_path / "cache").glob("??/*.json")
    stored = json.loads(entry.read_text())
    assert stored["content"] == VALID and stored["request"]["model"] == "test-model"
    entry.write_text("{ truncated")
    client.decompose(COMMAND, SCENARIO)
    assert len(server.requests) == 2


# --------------------------------------------------------------------- commands
def test_imagine_commands(server, tmp_path):
    answer = '```json\n["Fetch the red flag.", "Take blue to the switch, then the goal."]\n```'
    server.add(Reply(answer))
    result = make_client(server, tmp_path).imagine_commands(SCENARIO, 2)
    assert result.commands == ("Fetch the red flag.", "Take blue to the switch, then the goal.")
    prompt = server.requests[0].messages[1]["content"]
    assert '"n_robots": 3' in prompt and "exactly 2 strings" in prompt


@pytest.mark.parametrize(
    ("bad_answer", "expected"),
    [
        ('["Only one."]', "has 1 commands, expected exactly 2"),
        ('["Same thing.", "same   thing"]', "are the same"),
        ('["Fine.", 3]', "item 2 is int"),
        ('["Fine.", "  "]', "command 2 is empty"),
        ("Sure! Here you go: Fetch red. Fetch blue.", "no JSON list"),
        ('["Fine.", "Broken', "no JSON list"),
    ],
)
def test_invalid_command_lists_are_repaired(server, tmp_path, bad_answer, expected):
    server.add(Reply(bad_answer), Reply('["Fetch red.", "Fetch blue."]'))
    result = make_client(server, tmp_path).imagine_commands(SCENARIO, 2)
    assert result.commands == ("Fetch red.", "Fetch blue.") and result.attempts == 2
    repair = server.requests[1].messages[-1]["content"]
    assert expected in repair and repair.endswith("JSON list of strings only.")


def test_variants_are_separate_samples(server, tmp_path):
    server.add(Reply('["A.", "B."]'), Reply('["C.", "D."]'))
    client = make_client(server, tmp_path, temperature=0.8)
    first = client.imagine_commands(SCENARIO, 2, variant=0)
    second = client.imagine_commands(SCENARIO, 2, variant=1)
    assert first.commands != second.commands
    assert [r.body["seed"] for r in server.requests] == [0, 1]
    assert client.imagine_commands(SCENARIO, 2, variant=1).cached


def test_scenario_images_are_sent_as_image_parts(server, tmp_path):
    png = b"\x89PNG\r\n\x1a\nfake"
    server.add(Reply('["Go."]'))
    scenario = Scenario("rooms", subtasks=["Go to goal"], images=(png,))
    make_client(server, tmp_path).imagine_commands(scenario, 1)
    parts = server.requests[0].messages[1]["content"]
    assert parts[0]["type"] == "text"
    assert parts[1]["image_url"]["url"].startswith("data:image/png;base64,iVBORw0KGg")


# ------------------------------------------------------------------------ config
def test_config_from_environment():
    env = {
        "OPENAI_BASE_URL": "https://api.example.com/v1/",
        "TEAMDFA_LMM_MODEL": "qwen2.5-7b",
        "OPENAI_API_KEY": "sk-secret",
        "TEAMDFA_LMM_TIMEOUT": "12.5",
        "TEAMDFA_LMM_OFFLINE": "yes",
    }
    config = LMMConfig.from_env(env, max_repair_tries=1)
    assert config.endpoint == "https://api.example.com/v1/chat/completions"
    assert config.model == "qwen2.5-7b" and config.timeout_s == 12.5 and config.offline
    assert config.api_key_env == "OPENAI_API_KEY" and config.max_repair_tries == 1
    assert "sk-secret" not in config.to_json()
    own = LMMConfig.from_env({"TEAMDFA_LMM_API_KEY": "k", "OPENAI_API_KEY": "o"})
    assert own.api_key_env == "TEAMDFA_LMM_API_KEY"
    with pytest.raises(ValueError, match="TEAMDFA_LMM_TIMEOUT"):
        LMMConfig.from_env({"TEAMDFA_LMM_TIMEOUT": "soon"})


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="timeout_s"):
        LMMConfig(timeout_s=0)
    with pytest.raises(ValueError, match="offline"):
        LMMConfig(offline=True, cache_dir=None)
    with pytest.raises(LMMError, match="no model configured"):
        LMMClient(LMMConfig())


def test_prompt_example_is_a_valid_spec():
    # The example quoted to the model must itself pass our validation.
    dfa, _, _ = parse_decomposition(f"```yaml\n{prompts.SPEC_EXAMPLE}\n```", SCENARIO)
    assert dfa.accepts(["Blue", "Switch", "Goal"])


# ------------------------------------------------------------ parser properties
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.text(max_size=300)
    | st.sampled_from([VALID, UNKNOWN_EVENT, UNREACHABLE]).map(lambda s: s[: len(s) // 2])
)
def test_garbage_never_escapes_as_another_exception(text):
    for parse in (
        lambda: parse_decomposition(text, SCENARIO),
        lambda: parse_commands(text, 3),
    ):
        try:
            parse()
        except AnswerError as error:
            assert str(error)


@given(
    st.lists(
        st.text(min_size=1, max_size=30).filter(lambda s: s.strip()), min_size=1, max_size=6
    ).filter(
        lambda items: (
            len({" ".join(i.split()).casefold().rstrip(".!") for i in items}) == len(items)
        )
    )
)
def test_command_lists_round_trip(items):
    assert parse_commands(json.dumps(items), len(items)) == tuple(
        " ".join(i.split()) for i in items
    )


@st.composite
def dfas(draw):
    """Random complete DFAs over a subset of the test alphabet (sizes drawn first)."""
    n_states = draw(st.integers(1, 5))
    events = draw(st.lists(st.sampled_from(EVENTS), min_size=1, max_size=4, unique=True))
    table = draw(
        st.lists(
            st.lists(st.integers(0, n_states - 1), min_size=len(events), max_size=len(events)),
            min_size=n_states,
            max_size=n_states,
        )
    )
    accepting = draw(st.sets(st.integers(0, n_states - 1)))
    names = list(SUBTASKS)[:n_states]
    return DFA.from_table(table, events, accepting=accepting, states=names)


def _reaches_accepting(d: DFA) -> bool:
    seen, frontier = {d.initial}, deque([d.initial])
    while frontier:
        q = frontier.popleft()
        for t in d.table[q]:
            if int(t) not in seen:
                seen.add(int(t))
                frontier.append(int(t))
    return bool(seen & d.accepting)


@settings(max_examples=100, deadline=None)
@given(dfas(), st.booleans())
def test_decomposition_round_trips_dumped_specs(d, fenced):
    text = dumps_spec(d)
    answer = f"Sure.\n```yaml\n{text}```\nDone." if fenced else text
    if _reaches_accepting(d):
        dfa, _, _ = parse_decomposition(answer, SCENARIO)
        assert dfa.events == tuple(EVENTS)
        for event in EVENTS:  # the events the spec did not use self-loop
            column = dfa.table[:, dfa.event_index(event)]
            if event in d.events:
                assert np.array_equal(column, d.table[:, d.event_index(event)])
            else:
                assert np.array_equal(column, np.arange(d.n_states))
        assert dfa.states == d.states and dfa.accepting == d.accepting
    else:
        with pytest.raises(AnswerError, match="no accepting state is reachable"):
            parse_decomposition(answer, SCENARIO)


def test_answer_blocks():
    assert answer_blocks("```json\n[1]\n```\ntext\n```\n[2]\n```") == ["[1]\n", "[2]\n"]
    assert answer_blocks("<think>```[0]```</think>\n```yaml\na: 1") == ["a: 1"]
    assert answer_blocks("   ") == []


# ------------------------------------------------------------- library tasks
def _library():
    from teamdfa.automata.library import load_library

    return load_library()


@pytest.mark.parametrize("task_id", [task.id for task in _library()])
def test_library_task_round_trips_through_the_client(task_id, tmp_path):
    # A model that answers with the task's own spec gets exactly the task automaton back.
    task = _library()[task_id]
    scenario = Scenario.from_task(task, features={"n_robots": 4})
    answer = f"```yaml\n{dumps_spec(task.dfa)}```"
    with RecordedChatServer(responder=lambda body: Reply(answer)) as server:
        result = make_client(server, tmp_path).decompose(task.commands[0], scenario)
    assert result.dfa == task.dfa and result.attempts == 1
    assert set(result.descriptions) == set(task.dfa.labels)


@pytest.mark.parametrize(
    "answer", ["[" + "1" * 5000 + "]", "[" * 100_000, '{"a": ' * 50_000, "\udcff"]
)
def test_pathological_answers_are_invalid_not_crashes(answer):
    for parse in (lambda: parse_decomposition(answer, SCENARIO), lambda: parse_commands(answer, 1)):
        with pytest.raises(AnswerError):
            parse()


def test_pathological_envelope_is_retried(server, tmp_path):
    server.add(Reply(body=b"[" * 100_000), Reply(VALID))
    assert make_client(server, tmp_path).decompose(COMMAND, SCENARIO).attempts == 1
