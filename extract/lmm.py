"""The LMM client: task automata and operator commands from a language model.

Sec. IV-A of the paper ("Automatic generation of reasoning data") queries a large
(multimodal) language model twice: (a) for the *formal decomposition* of a task
command into sub-tasks and events, which here is a spec in the format of
:mod:`teamdfa.automata.spec`, and (b) for natural-language *commands* that match
procedurally generated scenarios, with the scenario's features in the prompt.

One client, :class:`LMMClient`, speaks the OpenAI-compatible chat-completions
protocol (``POST {base_url}/chat/completions``), which vLLM, llama.cpp's server,
Ollama and the hosted APIs all serve. It uses only the standard library. Each
request has a timeout; timeouts, dropped or truncated connections, 429 and 5xx
answers are retried with exponential backoff (honouring ``Retry-After``); any
other 4xx is an immediate :class:`LMMError`.

Every answer is parsed and validated; an invalid one goes back to the model with
the validation error in a repair turn, up to ``max_repair_tries`` times, after
which :class:`LMMError` names the last error. Nothing the model writes can raise
anything else. Raw answers are cached on disk, content-addressed by the model,
the full message list and the sampling settings (:mod:`teamdfa.extract.cache`),
so the dataset phase queries the model once and re-runs offline
(``offline=True`` serves from the cache only).

Examples:
    >>> import tempfile
    >>> from teamdfa.extract.testing import RecordedChatServer, Reply
    >>> scenario = Scenario(
    ...     name="flags",
    ...     events={"Blue": "the blue flag is found", "Red": "the red flag is found"},
    ...     subtasks={"find_blue": "", "find_red": "", "done": ""},
    ... )
    >>> answer = '["Find the blue flag, then the red one.", "Get red after blue."]'
    >>> with RecordedChatServer([Reply(answer)]) as server:
    ...     config = LMMConfig(base_url=server.base_url, model="m", cache_dir=tempfile.mkdtemp())
    ...     result = LMMClient(config).imagine_commands(scenario, 2)
    >>> result.commands
    ('Find the blue flag, then the red one.', 'Get red after blue.')
"""

from __future__ import annotations

import contextlib
import dataclasses
import email.utils
import http.client
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from teamdfa.automata import DFA, SpecError

from . import prompts
from .cache import JsonCache, content_key

__all__ = [
    "AnswerError",
    "ChatAnswer",
    "CommandSet",
    "Decomposition",
    "LMMClient",
    "LMMConfig",
    "LMMError",
    "Scenario",
    "answer_blocks",
    "parse_commands",
    "parse_decomposition",
]

T = TypeVar("T")

#: Bumped when the cache key material changes shape, so old entries are not misread.
CACHE_FORMAT = 1

#: HTTP statuses worth retrying: timeouts, conflicts, rate limits, server errors.
RETRY_STATUSES = frozenset({408, 409, 425, 429})


# ---------------------------------------------------------------------- config
@dataclass(frozen=True)
class LMMConfig:
    """Settings of the LMM client (written as JSON beside a dataset; holds no secret)."""

    base_url: str = "http://127.0.0.1:8000/v1"
    """Endpoint root, including the API version: requests go to ``{base_url}/chat/completions``
    (vLLM and llama.cpp ``http://host:8000/v1``, Ollama ``http://host:11434/v1``,
    OpenAI ``https://api.openai.com/v1``)."""

    model: str = ""
    """Model name sent in each request; part of every cache key. Required."""

    api_key_env: str = "TEAMDFA_LMM_API_KEY"
    """Name of the environment variable holding the API key (read at request time, never
    stored); unset or empty means no ``Authorization`` header (local servers)."""

    timeout_s: float = 120.0
    """Socket timeout per request in seconds (connect, and each read)."""

    max_retries: int = 4
    """Retries of one request after a timeout, dropped connection, 429 or 5xx."""

    backoff_s: float = 1.0
    """First retry delay in seconds; doubled on each further retry."""

    backoff_max_s: float = 30.0
    """Ceiling on one retry delay, including a server's ``Retry-After``."""

    temperature: float = 0.0
    """Sampling temperature; part of the cache key."""

    max_tokens: int | None = 2048
    """Answer length limit sent as ``max_tokens`` (None: server default); part of the key."""

    max_repair_tries: int = 3
    """How many times an invalid answer is sent back with its validation error
    before :class:`LMMError`; 0 disables repair."""

    cache_dir: str | None = ".teamdfa-cache/lmm"
    """Folder of the answer cache (relative to the working directory); None disables it."""

    offline: bool = False
    """Serve answers only from the cache; a miss is an :class:`LMMError`. Never connects."""

    def __post_init__(self) -> None:
        if self.timeout_s <= 0:
            raise ValueError(f"LMMConfig.timeout_s must be positive, got {self.timeout_s}")
        for name in ("max_retries", "max_repair_tries"):
            if getattr(self, name) < 0:
                raise ValueError(f"LMMConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.backoff_s < 0 or self.backoff_max_s < 0:
            raise ValueError("LMMConfig backoff delays must be >= 0")
        if self.offline and self.cache_dir is None:
            raise ValueError("LMMConfig.offline needs a cache_dir to serve answers from")

    @property
    def endpoint(self) -> str:
        """The full chat-completions URL."""
        return self.base_url.rstrip("/") + "/chat/completions"

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> LMMConfig:
        """Settings from the environment, then ``overrides`` on top.

        Reads ``TEAMDFA_LMM_BASE_URL`` (fallback ``OPENAI_BASE_URL``, ``OPENAI_API_BASE``),
        ``TEAMDFA_LMM_MODEL`` (fallback ``OPENAI_MODEL``), the key variable
        ``TEAMDFA_LMM_API_KEY`` (fallback ``OPENAI_API_KEY``: then ``api_key_env`` names
        it), ``TEAMDFA_LMM_TIMEOUT``, ``TEAMDFA_LMM_CACHE_DIR`` and
        ``TEAMDFA_LMM_OFFLINE`` (``1``/``true``/``yes``).

        Examples:
            >>> env = {"TEAMDFA_LMM_MODEL": "qwen2.5", "OPENAI_BASE_URL": "http://h:1/v1"}
            >>> config = LMMConfig.from_env(env)
            >>> config.model, config.base_url, config.api_key_env
            ('qwen2.5', 'http://h:1/v1', 'TEAMDFA_LMM_API_KEY')
            >>> LMMConfig.from_env({"OPENAI_API_KEY": "sk-x"}).api_key_env
            'OPENAI_API_KEY'
        """
        env = os.environ if environ is None else environ

        def first(*names: str) -> str | None:
            for name in names:
                value = env.get(name)
                if value:
                    return value
            return None

        values: dict[str, Any] = {}
        base_url = first("TEAMDFA_LMM_BASE_URL", "OPENAI_BASE_URL", "OPENAI_API_BASE")
        if base_url:
            values["base_url"] = base_url
        model = first("TEAMDFA_LMM_MODEL", "OPENAI_MODEL")
        if model:
            values["model"] = model
        if not env.get("TEAMDFA_LMM_API_KEY") and env.get("OPENAI_API_KEY"):
            values["api_key_env"] = "OPENAI_API_KEY"
        timeout = first("TEAMDFA_LMM_TIMEOUT")
        if timeout:
            try:
                values["timeout_s"] = float(timeout)
            except ValueError:
                raise ValueError(f"TEAMDFA_LMM_TIMEOUT is not a number: {timeout!r}") from None
        cache_dir = first("TEAMDFA_LMM_CACHE_DIR")
        if cache_dir:
            values["cache_dir"] = cache_dir
        offline = first("TEAMDFA_LMM_OFFLINE")
        if offline:
            values["offline"] = offline.strip().lower() in ("1", "true", "yes", "on")
        values.update(overrides)
        return cls(**values)

    def to_json(self) -> str:
        """The settings as JSON (no secret: only the *name* of the key variable)."""
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)


# ---------------------------------------------------------------------- errors
class LMMError(RuntimeError):
    """The language model could not deliver: unreachable, refused, or no valid answer.

    The message is one line naming the endpoint and the problem (HTTP status,
    what was wrong with the last answer).

    Attributes:
        endpoint: the chat-completions URL.
        status: the last HTTP status, where there was one.
        last_error: for invalid answers, the last validation error.
    """

    def __init__(
        self,
        message: str,
        *,
        endpoint: str | None = None,
        status: int | None = None,
        last_error: str | None = None,
    ) -> None:
        self.endpoint = endpoint
        self.status = status
        self.last_error = last_error
        super().__init__(" ".join(message.split()))


class AnswerError(ValueError):
    """An answer that does not validate; its message is what the repair turn sends back."""


# ------------------------------------------------------------------- scenarios
@dataclass(frozen=True, eq=False)
class Scenario:
    """What the prompts need to know about a task's world.

    Attributes:
        name: scenario or task name (shown to the model).
        events: the event alphabet, name -> meaning ("" if none); the answer may
            use only these. A sequence of names is accepted. Empty: any events.
        subtasks: the allowed sub-task names (state labels), name -> description.
            A sequence of names is accepted. Empty: any names.
        features: free-form features of a (procedurally generated) scenario:
            number of robots, colours, positions, ...; rendered as JSON in prompt (b).
        description: a sentence about the task family, if any.
        images: PNG images of the scenario, sent as image parts to a multimodal model.
    """

    name: str
    events: Mapping[str, str] = field(default_factory=dict)
    subtasks: Mapping[str, str] = field(default_factory=dict)
    features: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    images: tuple[bytes, ...] = ()

    def __post_init__(self) -> None:
        for name in ("events", "subtasks"):
            value = getattr(self, name)
            if isinstance(value, Mapping):
                value = {str(k): str(v or "") for k, v in value.items()}
            else:
                value = dict.fromkeys((str(v) for v in value), "")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "features", dict(self.features))
        object.__setattr__(self, "images", tuple(self.images))

    @classmethod
    def from_task(
        cls,
        task: Any,
        *,
        events: Sequence[str] | Mapping[str, str] | None = None,
        features: Mapping[str, Any] | None = None,
        images: Sequence[bytes] = (),
    ) -> Scenario:
        """The scenario of a library task (:class:`teamdfa.automata.library.task.Task`).

        Sub-tasks are the task automaton's labels with their descriptions; events
        default to the automaton's whole alphabet.

        Examples:
            >>> from teamdfa.automata.library import load_library
            >>> s = Scenario.from_task(load_library()["T2"])
            >>> "Find blue flag" in s.subtasks and "Blue" in s.events
            True
        """
        dfa = task.dfa
        subtasks: dict[str, str] = {}
        for label, text in zip(dfa.labels, task.descriptions, strict=True):
            subtasks.setdefault(str(label), str(text))
        return cls(
            name=str(getattr(task, "scenario", "") or task.id),
            events=dfa.events if events is None else events,
            subtasks=subtasks,
            features=dict(features or {}),
            images=tuple(images),
        )


# --------------------------------------------------------------------- results
@dataclass(frozen=True)
class ChatAnswer:
    """One assistant answer.

    Attributes:
        content: the answer text.
        finish_reason: the server's ``finish_reason`` (``"length"``: cut off).
        model: the model that answered, as the server reports it.
        cached: True if served from the on-disk cache.
        key: the cache key of the request.
    """

    content: str
    finish_reason: str | None
    model: str
    cached: bool
    key: str


@dataclass(frozen=True)
class Decomposition:
    """The validated formal decomposition of one command (prompt (a)).

    Attributes:
        command: the natural-language command.
        dfa: the task automaton, over the scenario's full alphabet in the
            scenario's order (events the answer did not mention self-loop).
        spec_text: the spec block of the accepted answer.
        descriptions: sub-task label -> description: the scenario's, else the spec's.
        attempts: answers requested (1 = the first one was valid).
        errors: validation errors of the rejected answers, in order.
        cached: True if every answer came from the cache.
    """

    command: str
    dfa: DFA
    spec_text: str
    descriptions: Mapping[str, str]
    attempts: int
    errors: tuple[str, ...]
    cached: bool


@dataclass(frozen=True)
class CommandSet:
    """Validated natural-language commands for one scenario (prompt (b)).

    Attributes:
        scenario: the scenario name.
        commands: the distinct commands, as many as asked for.
        attempts: answers requested; errors: validation errors of rejected ones.
        cached: True if every answer came from the cache.
    """

    scenario: str
    commands: tuple[str, ...]
    attempts: int
    errors: tuple[str, ...]
    cached: bool


# ---------------------------------------------------------------------- client
class LMMClient:
    """An OpenAI-compatible chat-completions client with retries, repair and a cache.

    Args:
        config: the settings; :meth:`LMMConfig.from_env` reads them from the environment.
        sleep: the function used to wait between retries (tests pass a recorder).
    """

    def __init__(self, config: LMMConfig, *, sleep: Callable[[float], None] = time.sleep) -> None:
        if not config.model:
            raise LMMError(
                "no model configured: set TEAMDFA_LMM_MODEL or LMMConfig.model",
                endpoint=config.endpoint,
            )
        self.config = config
        self.cache = JsonCache(config.cache_dir) if config.cache_dir is not None else None
        self._sleep = sleep
        self.requests_sent = 0
        self.cache_hits = 0

    # ---------------------------------------------------------- the two prompts
    def decompose(self, command: str, scenario: Scenario) -> Decomposition:
        """Prompt (a): the task automaton of ``command``, validated against ``scenario``.

        Raises:
            LMMError: the model is unreachable, or gave no valid spec after the repair tries.
        """
        messages = prompts.decomposition_messages(command, scenario)
        (dfa, spec_text, spec_descriptions), attempts, errors, cached = self._ask_valid(
            messages,
            lambda answer: parse_decomposition(answer.content, scenario, answer.finish_reason),
            repair=prompts.SPEC_REPAIR,
            what=f"decomposition of {command!r}",
        )
        descriptions: dict[str, str] = {}
        for state, label in zip(dfa.states, dfa.labels, strict=True):
            text = scenario.subtasks.get(str(label)) or spec_descriptions.get(str(state), "")
            if text and str(label) not in descriptions:
                descriptions[str(label)] = text
        return Decomposition(command, dfa, spec_text, descriptions, attempts, errors, cached)

    def decompose_many(
        self,
        items: Sequence[tuple[str, Scenario]],
        *,
        skip_failures: bool = False,
        progress: bool = True,
    ) -> tuple[list[Decomposition], list[tuple[str, str]]]:
        """:meth:`decompose` for many ``(command, scenario)`` pairs, with a progress bar.

        Args:
            items: the commands and their scenarios.
            skip_failures: collect an :class:`LMMError` for an invalid answer and go on,
                instead of raising it. Transport failures always raise.
            progress: show a progress bar with ETA (off in tests and pipes).

        Returns:
            The decompositions, in order, and ``(command, error message)`` of skipped ones.
        """
        results: list[Decomposition] = []
        failures: list[tuple[str, str]] = []
        with _progress(progress, len(items), "decomposing commands") as advance:
            for command, scenario in items:
                try:
                    results.append(self.decompose(command, scenario))
                except LMMError as error:
                    if not skip_failures or error.last_error is None:
                        raise
                    failures.append((command, str(error)))
                advance()
        return results, failures

    def imagine_commands(
        self, scenario: Scenario, n: int, *, variant: int | None = None
    ) -> CommandSet:
        """Prompt (b): ``n`` distinct natural-language commands for ``scenario``.

        Args:
            scenario: the scenario; its features and images go into the prompt.
            n: how many commands.
            variant: a sample index sent as the request ``seed`` and made part of the
                cache key, to draw several different answers for the same prompt.

        Raises:
            LMMError: unreachable, or no valid list after the repair tries.
        """
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        messages = prompts.command_messages(scenario, n)
        commands, attempts, errors, cached = self._ask_valid(
            messages,
            lambda answer: parse_commands(answer.content, n, answer.finish_reason),
            repair=prompts.COMMANDS_REPAIR,
            what=f"{n} commands for scenario {scenario.name!r}",
            seed=variant,
        )
        return CommandSet(scenario.name, commands, attempts, errors, cached)

    # ---------------------------------------------------------------- protocol
    def chat(self, messages: Sequence[Mapping[str, Any]], *, seed: int | None = None) -> ChatAnswer:
        """One answer to ``messages``, from the cache or the server (with retries).

        Raises:
            LMMError: offline cache miss, non-retryable HTTP error, or retries exhausted.
        """
        config = self.config
        messages = [dict(m) for m in messages]
        key_material = {
            "format": CACHE_FORMAT,
            "model": config.model,
            "messages": messages,
            "temperature": config.temperature,
            "max_tokens": config.max_tokens,
            "seed": seed,
        }
        key = content_key(key_material)
        if self.cache is not None:
            entry = self.cache.get(key)
            if isinstance(entry, dict) and isinstance(entry.get("content"), str):
                self.cache_hits += 1
                return ChatAnswer(
                    entry["content"], entry.get("finish_reason"), entry.get("model", ""), True, key
                )
        if config.offline:
            raise LMMError(
                f"offline mode: no cached answer for model {config.model!r} "
                f"(key {key[:16]}..., cache {config.cache_dir})",
                endpoint=config.endpoint,
            )
        payload: dict[str, Any] = {
            "model": config.model,
            "messages": messages,
            "temperature": config.temperature,
        }
        if config.max_tokens is not None:
            payload["max_tokens"] = config.max_tokens
        if seed is not None:
            payload["seed"] = seed
        body = self._post_with_retries(payload)
        content, finish_reason, model = _read_choice(body, config.endpoint)
        if self.cache is not None:
            self.cache.put(
                key,
                {
                    "request": key_material,
                    "content": content,
                    "finish_reason": finish_reason,
                    "model": model,
                },
            )
        return ChatAnswer(content, finish_reason, model, False, key)

    def _ask_valid(
        self,
        messages: list[dict[str, Any]],
        parse: Callable[[ChatAnswer], T],
        *,
        repair: str,
        what: str,
        seed: int | None = None,
    ) -> tuple[T, int, tuple[str, ...], bool]:
        errors: list[str] = []
        all_cached = True
        tries = 1 + self.config.max_repair_tries
        for attempt in range(1, tries + 1):
            answer = self.chat(messages, seed=seed)
            all_cached = all_cached and answer.cached
            try:
                return parse(answer), attempt, tuple(errors), all_cached
            except AnswerError as error:
                message = str(error)
            errors.append(message)
            messages = [
                *messages,
                {"role": "assistant", "content": answer.content},
                {"role": "user", "content": repair.format(error=message)},
            ]
        raise LMMError(
            f"{what}: no valid answer from model {self.config.model!r} after {tries} "
            f"tries; last error: {errors[-1]}",
            endpoint=self.config.endpoint,
            last_error=errors[-1],
        )

    def _post_with_retries(self, payload: dict[str, Any]) -> dict[str, Any]:
        config = self.config
        data = json.dumps(payload).encode("utf-8")
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        api_key = os.environ.get(config.api_key_env, "")
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        last_problem = ""
        last_status: int | None = None
        for attempt in range(config.max_retries + 1):
            retry_after: float | None = None
            request = urllib.request.Request(config.endpoint, data=data, headers=headers)
            self.requests_sent += 1
            try:
                with urllib.request.urlopen(request, timeout=config.timeout_s) as response:
                    raw = response.read()
                    last_status = response.status
                try:
                    body = json.loads(raw.decode("utf-8"))
                except (ValueError, RecursionError) as error:  # incl. JSON and UTF-8 errors
                    last_problem = f"response body is not JSON ({error})"
                else:
                    if isinstance(body, dict) and "choices" in body:
                        return body
                    if isinstance(body, dict) and "error" in body:
                        last_problem = f"server error in body: {_error_text(body)}"
                    else:
                        raise LMMError(
                            f"{config.endpoint}: not a chat-completions response "
                            f"(no 'choices'): {_snippet(raw)}",
                            endpoint=config.endpoint,
                            status=last_status,
                        )
            except urllib.error.HTTPError as error:
                last_status = error.code
                detail = _error_text(_json_or_none(_safe_read(error))) or error.reason
                if error.code not in RETRY_STATUSES and error.code < 500:
                    raise LMMError(
                        f"{config.endpoint}: HTTP {error.code}: {detail}",
                        endpoint=config.endpoint,
                        status=error.code,
                    ) from None
                last_problem = f"HTTP {error.code}: {detail}"
                retry_after = _retry_after(error.headers.get("Retry-After"))
            except urllib.error.URLError as error:
                reason = error.reason
                if isinstance(reason, TimeoutError):
                    last_problem = f"timed out after {config.timeout_s:g} s"
                else:
                    last_problem = f"cannot connect ({reason})"
            except TimeoutError:
                last_problem = f"timed out after {config.timeout_s:g} s"
            except http.client.IncompleteRead as error:
                last_problem = f"truncated response ({len(error.partial)} bytes received)"
            except (http.client.HTTPException, ConnectionError, OSError) as error:
                last_problem = f"connection failed ({type(error).__name__}: {error})"
            if attempt == config.max_retries:
                break
            delay = min(config.backoff_max_s, config.backoff_s * 2**attempt)
            if retry_after is not None:
                delay = min(config.backoff_max_s, max(delay, retry_after))
            self._sleep(delay)
        raise LMMError(
            f"{config.endpoint}: gave up after {config.max_retries + 1} attempts; "
            f"last problem: {last_problem}",
            endpoint=config.endpoint,
            status=last_status,
        )


# ------------------------------------------------------------- answer parsing
_FENCE = re.compile(r"```[ \t]*([A-Za-z0-9_+-]*)[^\n]*\n(.*?)(?:```|\Z)", re.DOTALL)
_THINK = re.compile(r"<think>.*?(?:</think>|\Z)", re.DOTALL | re.IGNORECASE)


def answer_blocks(text: str) -> list[str]:
    """Candidate payloads of an answer: its fenced code blocks, else the bare text.

    ``<think>...</think>`` reasoning is dropped first; an unterminated fence (a
    truncated answer) yields what follows it.

    Examples:
        >>> answer_blocks("Here:\\n```yaml\\na: 1\\n```\\nDone.")
        ['a: 1\\n']
        >>> answer_blocks("<think>hmm</think> [1, 2]")
        ['[1, 2]']
    """
    text = _THINK.sub("", text)
    blocks = [match.group(2) for match in _FENCE.finditer(text)]
    blocks = [block for block in blocks if block.strip()]
    if blocks:
        return blocks
    return [text.strip()] if text.strip() else []


def parse_decomposition(
    text: str, scenario: Scenario, finish_reason: str | None = None
) -> tuple[DFA, str, dict[str, str]]:
    """Parse and validate a spec answer.

    Returns:
        The DFA (over the scenario's alphabet, in its order), the spec block that
        was accepted, and the per-state descriptions the spec gave.

    Checks, in order: a spec is present and parses (:func:`teamdfa.automata.spec.loads_spec`,
    which also rejects nondeterminism); its events are in the scenario's alphabet;
    its sub-task labels are allowed; an accepting state is reachable.

    Raises:
        AnswerError: naming what is wrong, phrased for the model to fix.
    """
    from teamdfa.automata.search import shortest_accepted
    from teamdfa.automata.spec import loads_task_spec

    cut = (
        " The answer was cut off at the length limit: write a shorter spec."
        if finish_reason == "length"
        else ""
    )
    blocks = answer_blocks(text)
    if not blocks:
        raise AnswerError("the answer is empty; reply with the spec in one ```yaml block." + cut)
    first_error: str | None = None
    spec = None
    spec_text = ""
    for block in blocks:
        try:
            spec = loads_task_spec(block, source="answer")
        except SpecError as error:
            first_error = first_error or str(error)
            continue
        except Exception as error:  # garbage must surface as an invalid answer, never a crash
            first_error = (
                first_error or f"answer: unreadable spec ({type(error).__name__}: {error})"
            )
            continue
        spec_text = block
        break
    if spec is None:
        raise AnswerError(f"{first_error}.{cut}" if cut else str(first_error))
    dfa = spec.dfa
    if scenario.events:
        unknown = [e for e in dfa.events if e not in scenario.events]
        if unknown:
            raise AnswerError(
                f"unknown event(s) {unknown}: use only the scenario's events {list(scenario.events)}"
            )
    if scenario.subtasks:
        bad = [
            (state, label)
            for state, label in zip(dfa.states, dfa.labels, strict=True)
            if not _allowed_label(label, scenario.subtasks)
        ]
        if bad:
            shown = ", ".join(f"state {s!r} has sub-task {lab!r}" for s, lab in bad[:5])
            raise AnswerError(
                f"unknown sub-task(s): {shown}; every state's sub-task must be one of "
                f"{list(scenario.subtasks)}"
            )
    witness = shortest_accepted(dfa)
    if witness is None:
        raise AnswerError(
            f"no accepting state is reachable from the initial state {dfa.initial_name!r}: "
            "the task could never be completed"
        )
    if scenario.events:
        dfa = _align_events(dfa, tuple(scenario.events))
    descriptions = {str(state): text for state, text in spec.descriptions.items()}
    return dfa, spec_text, descriptions


def parse_commands(text: str, n: int, finish_reason: str | None = None) -> tuple[str, ...]:
    """Parse and validate a JSON list of ``n`` distinct, non-empty command strings.

    Raises:
        AnswerError: naming what is wrong, phrased for the model to fix.

    Examples:
        >>> parse_commands('```json\\n["Go to red.", "Find blue."]\\n```', 2)
        ('Go to red.', 'Find blue.')
        >>> parse_commands('["a", "A "]', 2)
        Traceback (most recent call last):
        ...
        teamdfa.extract.lmm.AnswerError: commands 1 and 2 are the same ('A'); all must differ
    """
    cut = " The answer was cut off at the length limit." if finish_reason == "length" else ""
    value: Any = None
    problem = "the answer has no JSON list"
    for block in answer_blocks(text):
        start, end = block.find("["), block.rfind("]")
        if start < 0 or end < start:
            continue
        try:
            value = json.loads(block[start : end + 1])
        except (ValueError, RecursionError) as error:
            problem = f"the JSON list does not parse ({error})"
            continue
        break
    if not isinstance(value, list):
        raise AnswerError(f"{problem}; reply with a JSON list of {n} strings only.{cut}")
    commands: list[str] = []
    seen: dict[str, int] = {}
    for index, item in enumerate(value, start=1):
        if not isinstance(item, str):
            raise AnswerError(f"item {index} is {type(item).__name__}, not a string")
        command = " ".join(item.split())
        if not command:
            raise AnswerError(f"command {index} is empty")
        folded = command.casefold().rstrip(".!")
        if folded in seen:
            raise AnswerError(
                f"commands {seen[folded]} and {index} are the same ({command!r}); all must differ"
            )
        seen[folded] = index
        commands.append(command)
    if len(commands) != n:
        raise AnswerError(f"the list has {len(commands)} commands, expected exactly {n}.{cut}")
    return tuple(commands)


# -------------------------------------------------------------------- helpers
@contextlib.contextmanager
def _progress(enabled: bool, total: int, what: str) -> Iterator[Callable[[], None]]:
    """A rich progress bar with ETA when enabled and rich is installed, else a no-op."""
    if not enabled:
        yield lambda: None
        return
    try:
        from rich.console import Console
        from rich.progress import Progress
    except ImportError:
        yield lambda: None
        return
    columns = Progress.get_default_columns()
    with Progress(*columns, transient=True, console=Console(stderr=True)) as bar:
        task = bar.add_task(what, total=total)
        yield lambda: bar.advance(task)


#: How the spec format names the states of an ``any_order`` product ("a + b").
_PRODUCT_JOIN = " + "


def _allowed_label(label: object, allowed: Mapping[str, str]) -> bool:
    """A state label is allowed if it, or each part of a product label, is a sub-task.

    The spec's own ``violated`` state (a broken ``mutex``) is a failure, not a sub-task.
    """
    from teamdfa.automata.spec import VIOLATED

    if not isinstance(label, str):
        return False
    if label in allowed or label == VIOLATED:
        return True
    parts = label.split(_PRODUCT_JOIN)
    return len(parts) > 1 and all(part in allowed for part in parts)


def _align_events(dfa: DFA, events: tuple[str, ...]) -> DFA:
    """``dfa`` over ``events`` (a superset of its own), new events self-looping."""
    if dfa.events == events:
        return dfa
    import numpy as np

    n = dfa.n_states
    table = np.repeat(np.arange(n, dtype=np.int32)[:, None], len(events), axis=1)
    for column, event in enumerate(events):
        if event in dfa.events:
            table[:, column] = dfa.table[:, dfa.event_index(event)]
    return DFA.from_table(
        table,
        events,
        initial=dfa.initial,
        accepting=dfa.accepting,
        states=dfa.states,
        labels=dfa.labels,
    )


def _read_choice(body: dict[str, Any], endpoint: str) -> tuple[str, str | None, str]:
    try:
        choice = body["choices"][0]
        message = choice["message"]
    except (KeyError, IndexError, TypeError):
        raise LMMError(
            f"{endpoint}: response has no choices[0].message: {_snippet(json.dumps(body))}",
            endpoint=endpoint,
        ) from None
    content = message.get("content") if isinstance(message, dict) else None
    if isinstance(content, list):  # content parts
        content = "".join(part.get("text", "") for part in content if isinstance(part, dict))
    if not isinstance(content, str):
        content = ""
    finish_reason = choice.get("finish_reason") if isinstance(choice, dict) else None
    model = body.get("model")
    return content, finish_reason if isinstance(finish_reason, str) else None, str(model or "")


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _safe_read(error: urllib.error.HTTPError) -> bytes:
    try:
        return error.read()
    except (OSError, http.client.HTTPException):
        return b""


def _json_or_none(raw: bytes) -> Any:
    try:
        return json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError):
        return _snippet(raw) or None


def _error_text(body: Any) -> str:
    if isinstance(body, dict):
        error = body.get("error", body)
        if isinstance(error, dict):
            return _snippet(str(error.get("message", error)))
        return _snippet(str(error))
    return "" if body is None else _snippet(str(body))


def _snippet(raw: bytes | str, limit: int = 160) -> str:
    text = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
