"""The distiller: a command-conditioned GRU that emulates many task automata (paper, Sec. IV-B).

``x_k = GRU(x_{k-1}, [p_k ; c])`` with ``c = MLP(E)`` the projected command embedding,
fed at every step, and a single linear decoder ``d(x_k) -> sub-task logits``.

Step-0 convention: ``x_{-1} = x_init`` (a learned vector, one per model), ``p_0`` is the
one-hot of ``"No event"``, so ``h_0 = argmax d(GRU(x_init, [No event ; c]))`` is the
initial sub-task, decided by the command alone. Inputs ``p_k`` may be multi-hot
(aggregated neighbour events) or all-zero (an event bit dropped) at inference.

Quantized state (``DistillerConfig.state_levels = L > 0``, off by default): after every
step each hidden unit is rounded to the grid ``{k / L : k = -L..L}`` (``L = 1``: ternary
``{-1, 0, 1}``), trained with the straight-through estimator (the rounding's gradient is
taken as the identity), as in the quantized bottleneck networks of Koul, Greydanus and Fern
(ICLR 2019). The GRU is then a finite-state machine: the states it can reach form a finite
set, which :mod:`teamdfa.verify.certify` enumerates exactly (the enclosure of a step's
pre-rounding value is a point box unless it straddles a rounding threshold). ``L`` must be a
power of two, so that scaling, rounding and the grid values are exact in float32 and
float64 alike.

Command encoders (``DistillerConfig.command_encoder``):

* ``"mlp"``: ``c = MLP(E)`` on the pooled sentence embedding (the paper's);
* ``"tokens"``: an order-aware encoder over token-level embeddings: tokens are projected,
  run through a small bidirectional GRU (on the real tokens only: padding-invariant),
  mean-pooled, concatenated with the pooled embedding and fed to the same MLP (word order
  survives, which pooling nearly erases);
* ``"attention"``: the same, with one pre-norm self-attention block (sinusoidal positions,
  ``token_heads`` heads, a feed-forward layer) in place of the bidirectional GRU and
  mean- and max-pooling over the real tokens. Every token is read at once instead of one
  after another, so long commands cost less (3x less than the GRU at 126 tokens).

Examples:
    >>> import torch
    >>> cfg = DistillerConfig(events=("a", "No event"), subtasks=("s0", "s1"),
    ...                       embed_dim=8, hidden=16, command_hidden=(12,), command_dim=4)
    >>> model = Distiller(cfg)
    >>> logits, hidden = model(torch.zeros(3, 5, 2), torch.zeros(3, 8))
    >>> tuple(logits.shape), tuple(hidden.shape)
    ((3, 5, 2), (3, 5, 16))
    >>> model.parameter_count() == sum(p.numel() for p in model.parameters())
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["COMMAND_ENCODERS", "Distiller", "DistillerConfig", "round_to_grid"]

#: The command encoders of :attr:`DistillerConfig.command_encoder`.
COMMAND_ENCODERS = ("mlp", "tokens", "attention")

#: Longest command the ``"attention"`` encoder's position table covers (MiniLM reads 256).
MAX_TOKENS = 512

#: Most commands one pass of the token encoder reads: every command of a 1,000-task
#: table at once (20,000 x 126 tokens, float32 copies and attention scores) took 11 GB.
TOKEN_PASS = 512


def round_to_grid(hidden: torch.Tensor, levels: int) -> torch.Tensor:
    """``round(levels * hidden) / levels`` (half to even), the quantized state of
    :attr:`DistillerConfig.state_levels`; identity for ``levels == 0``. No gradient."""
    if not levels:
        return hidden
    return torch.round(hidden * levels) / levels


@dataclass(frozen=True)
class DistillerConfig:
    """Shape and vocabulary of a distiller model (saved as ``config.json``)."""

    events: tuple[str, ...]
    """Global event alphabet: input column ``j`` is ``events[j]``; includes ``"No event"``."""
    subtasks: tuple[str, ...]
    """Sub-task classes: decoder output ``c`` is ``subtasks[c]``."""
    embed_dim: int = 384
    """Dimension of the command (sentence) embedding E."""
    hidden: int = 96
    """GRU hidden size (the automaton's memory)."""
    command_hidden: tuple[int, ...] = (96,)
    """Hidden layer sizes of the command MLP (ReLU after each)."""
    command_dim: int = 32
    """Size of the projected command c fed to the GRU at every step."""
    command_encoder: str = "mlp"
    """``"mlp"`` (pooled embedding), ``"tokens"`` or ``"attention"`` (order-aware, over
    token embeddings)."""
    token_dim: int = 32
    """Token encoders: projection size of each token (and of each GRU direction)."""
    token_heads: int = 2
    """``"attention"`` encoder: attention heads (``token_dim`` must divide by it)."""
    learn_initial_state: bool = True
    """Whether ``x_init`` is learned (else fixed at zero)."""
    state_levels: int = 0
    """``L > 0``: round each hidden unit to the grid ``k / L`` after every step (a power of
    two; see the module docstring); 0: a continuous state (the paper's GRU)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "events", tuple(self.events))
        object.__setattr__(self, "subtasks", tuple(self.subtasks))
        object.__setattr__(self, "command_hidden", tuple(int(h) for h in self.command_hidden))
        if self.command_encoder not in COMMAND_ENCODERS:
            raise ValueError(
                f"command_encoder must be one of {', '.join(COMMAND_ENCODERS)}, "
                f"got {self.command_encoder!r}"
            )
        if self.command_encoder == "attention" and (
            self.token_heads < 1 or self.token_dim % self.token_heads
        ):
            raise ValueError(
                f"token_dim {self.token_dim} must be a multiple of token_heads {self.token_heads}"
            )
        if not self.events or not self.subtasks:
            raise ValueError("a distiller needs at least one event and one sub-task")
        levels = self.state_levels
        if not isinstance(levels, int) or levels < 0 or (levels & (levels - 1)):
            raise ValueError(f"state_levels must be 0 or a power of two, got {levels!r}")

    @property
    def reads_tokens(self) -> bool:
        """Whether the command encoder reads token embeddings (besides the pooled one)."""
        return self.command_encoder != "mlp"

    @property
    def n_events(self) -> int:
        return len(self.events)

    @property
    def n_subtasks(self) -> int:
        return len(self.subtasks)


class Distiller(nn.Module):
    """GRU over event vectors conditioned on a command embedding; see the module docstring."""

    def __init__(self, config: DistillerConfig) -> None:
        super().__init__()
        self.config = config
        mlp_in = config.embed_dim
        if config.command_encoder == "tokens":
            self.token_projection = nn.Linear(config.embed_dim, config.token_dim)
            self.token_gru = nn.GRU(
                config.token_dim, config.token_dim, batch_first=True, bidirectional=True
            )
            mlp_in += 2 * config.token_dim
        elif config.command_encoder == "attention":
            self.token_projection = nn.Linear(config.embed_dim, config.token_dim)
            self.token_attention = TokenAttention(config.token_dim, config.token_heads)
            mlp_in += 2 * config.token_dim
        layers: list[nn.Module] = []
        for width in config.command_hidden:
            layers += [nn.Linear(mlp_in, width), nn.ReLU()]
            mlp_in = width
        layers.append(nn.Linear(mlp_in, config.command_dim))
        self.command_mlp = nn.Sequential(*layers)
        self.gru = nn.GRU(config.n_events + config.command_dim, config.hidden, batch_first=True)
        self.decoder = nn.Linear(config.hidden, config.n_subtasks)
        self.initial_state = nn.Parameter(
            torch.zeros(config.hidden), requires_grad=config.learn_initial_state
        )

    # ---------------------------------------------------------------------- API
    def encode_command(
        self,
        command: torch.Tensor,
        tokens: torch.Tensor | None = None,
        token_mask: torch.Tensor | None = None,
        *,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Project commands: ``command (B, embed_dim)`` [+ ``tokens (B, T, embed_dim)``,
        ``token_mask (B, T)`` bool for the ``"tokens"`` encoder] -> ``(B, command_dim)``.

        With ``rows (B,)`` (long), ``tokens`` and ``token_mask`` are a table ``(N, T, ...)``
        and batch row ``i`` reads table row ``rows[i]``: the token encoder runs once per
        distinct row, not once per batch row (a training batch repeats few commands).
        """
        features = command
        if self.config.reads_tokens:
            if tokens is None or token_mask is None:
                raise ValueError(
                    f"the {self.config.command_encoder!r} command encoder needs tokens and "
                    "token_mask"
                )
            if rows is None:
                pooled = self._pool_in_passes(tokens, token_mask, None)
            else:
                distinct, inverse = torch.unique(rows, return_inverse=True)
                pooled = self._pool_in_passes(tokens, token_mask, distinct)[inverse]
            features = torch.cat([command, pooled], dim=-1)
        return self.command_mlp(features)

    def _pool_in_passes(
        self, tokens: torch.Tensor, token_mask: torch.Tensor, index: torch.Tensor | None
    ) -> torch.Tensor:
        """:meth:`pool_tokens` of the table rows ``index`` (all rows if None), at most
        :data:`TOKEN_PASS` commands at a time (each command's features depend on its own
        tokens only)."""
        n = len(tokens) if index is None else len(index)
        if n <= TOKEN_PASS:  # one pass (and no loop in a traced graph)
            if index is None:
                return self.pool_tokens(tokens, token_mask)
            return self.pool_tokens(tokens[index], token_mask[index])
        parts = []
        for lo in range(0, n, TOKEN_PASS):
            rows = slice(lo, lo + TOKEN_PASS) if index is None else index[lo : lo + TOKEN_PASS]
            parts.append(self.pool_tokens(tokens[rows], token_mask[rows]))
        return torch.cat(parts)

    def pool_tokens(self, tokens: torch.Tensor, token_mask: torch.Tensor) -> torch.Tensor:
        """The token encoder's order-aware features: ``tokens (B, T, embed_dim)``,
        ``token_mask (B, T)`` bool (real tokens first) -> ``(B, 2 * token_dim)``.

        Both encoders read each command's real tokens only (the GRU packed, the attention
        masked), so the result does not depend on how much padding follows them: a command
        padded to 32 tokens in a dataset and the same command embedded alone (as the
        verifier does) give the same features.
        """
        weight = self.token_projection.weight
        if tokens.dtype != weight.dtype:  # stored as float16 (DatasetConfig.token_dtype)
            tokens = tokens.to(weight.dtype)
        projected = torch.tanh(self.token_projection(tokens))
        if self.config.command_encoder == "attention":
            return self.token_attention(projected, token_mask)
        lengths = token_mask.sum(1).clamp_min(1)
        # No slicing to the longest command: a Python int taken from the data would be
        # frozen into an exported (traced) graph; padding costs little at these lengths.
        steps = tokens.shape[1]
        packed = nn.utils.rnn.pack_padded_sequence(
            projected, lengths.cpu(), batch_first=True, enforce_sorted=False
        )
        out, _ = self.token_gru(packed)
        out, _ = nn.utils.rnn.pad_packed_sequence(out, batch_first=True, total_length=steps)
        weights = token_mask.to(out.dtype).unsqueeze(-1)
        return (out * weights).sum(1) / weights.sum(1).clamp_min(1.0)

    def gates(
        self, inputs: torch.Tensor, previous: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The GRU's gates at given steps (as :class:`torch.nn.GRU` computes them).

        Args:
            inputs: ``(..., n_events + command_dim)`` step inputs ``[p_k ; c]``.
            previous: ``(..., hidden)`` states ``x_{k-1}`` before those steps.

        Returns:
            ``(reset, update, candidate)``, each ``(..., hidden)``: ``r_k``, ``z_k`` and
            ``n_k``, with ``x_k = (1 - z_k) * n_k + z_k * x_{k-1}``.
        """
        gru = self.gru
        return self._gates(nn.functional.linear(inputs, gru.weight_ih_l0, gru.bias_ih_l0), previous)

    def _gates(self, gi: torch.Tensor, previous: torch.Tensor):
        """:meth:`gates` from the input pre-activations ``gi = W_ih [p ; c] + b_ih``."""
        gru = self.gru
        gh = nn.functional.linear(previous, gru.weight_hh_l0, gru.bias_hh_l0)
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        reset = torch.sigmoid(i_r + h_r)
        update = torch.sigmoid(i_z + h_z)
        candidate = torch.tanh(i_n + reset * h_n)
        return reset, update, candidate

    def quantize(self, hidden: torch.Tensor) -> torch.Tensor:
        """The state grid of ``state_levels`` (identity when 0): rounded values forward,
        the identity's gradient backward (straight-through)."""
        if not self.config.state_levels:
            return hidden
        return hidden + (round_to_grid(hidden, self.config.state_levels) - hidden).detach()

    def forward(
        self,
        events: torch.Tensor,
        command: torch.Tensor,
        state: torch.Tensor | None = None,
        *,
        tokens: torch.Tensor | None = None,
        token_mask: torch.Tensor | None = None,
        projected: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run sequences.

        Args:
            events: ``(B, T, n_events)`` one-hot / multi-hot event vectors ``p_k``.
            command: ``(B, embed_dim)`` command embeddings E (ignored if ``projected``).
            state: ``(B, hidden)`` state before step 0; default ``x_init``.
            tokens, token_mask: token embeddings for the ``"tokens"`` encoder.
            projected: ``(B, command_dim)`` an already projected command.

        Returns:
            ``(logits, hidden)``: ``(B, T, n_subtasks)`` and ``(B, T, hidden)`` (``x_k``).
        """
        if projected is None:
            projected = self.encode_command(command, tokens, token_mask)
        batch, steps, _ = events.shape
        inputs = torch.cat([events, projected.unsqueeze(1).expand(batch, steps, -1)], dim=-1)
        if state is None:
            state = self.initial_state.expand(batch, -1)
        if not self.config.state_levels:
            hidden, _ = self.gru(inputs, state.unsqueeze(0).contiguous())
            return self.decoder(hidden), hidden
        # Quantized: the rounding sits between steps, so the cell runs one step at a time.
        gru = self.gru
        gi = nn.functional.linear(inputs, gru.weight_ih_l0, gru.bias_ih_l0)
        steps_out = []
        for k in range(steps):
            _, update, candidate = self._gates(gi[:, k], state)
            state = self.quantize((1 - update) * candidate + update * state)
            steps_out.append(state)
        hidden = torch.stack(steps_out, 1) if steps else state.new_zeros(batch, 0, state.shape[-1])
        return self.decoder(hidden), hidden

    def parameter_count(self) -> int:
        """Number of parameters (fixed ``x_init`` included)."""
        return sum(p.numel() for p in self.parameters())

    def one_hot(self, event_indices: torch.Tensor) -> torch.Tensor:
        """``(B, T)`` event indices -> ``(B, T, n_events)`` one-hot in the model's dtype."""
        dtype = self.decoder.weight.dtype
        return nn.functional.one_hot(event_indices.long(), self.config.n_events).to(dtype)


class TokenAttention(nn.Module):
    """The ``"attention"`` encoder's block: ``(B, T, d)`` projected tokens and ``(B, T)``
    mask -> ``(B, 2 d)``, the mean and the max over the real tokens of one pre-norm
    transformer layer (self-attention, then a feed-forward layer, each residual).

    Word order enters through fixed sinusoidal positions added to the tokens (a command's
    first real token is position 0). Padding never enters: it is masked out of every key
    and of both pools. Written with plain operations (no ``nn.MultiheadAttention`` fast
    path), so it runs in float64 for the verifier and exports to ONNX as it is.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.attention_norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.feed_forward_norm = nn.LayerNorm(dim)
        self.feed_forward = nn.Sequential(
            nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim)
        )
        position = torch.arange(MAX_TOKENS, dtype=torch.float64)[:, None]
        frequency = 10_000.0 ** (-torch.arange(0, dim, 2, dtype=torch.float64) / dim)
        table = torch.zeros(MAX_TOKENS, dim, dtype=torch.float64)
        table[:, 0::2] = torch.sin(position * frequency)
        table[:, 1::2] = torch.cos(position * frequency)[:, : dim // 2]
        # Not saved with the weights: a function of the shape alone.
        self.register_buffer("positions", table.float(), persistent=False)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        batch, steps, dim = tokens.shape
        if steps > MAX_TOKENS:
            raise ValueError(f"a command of {steps} tokens is longer than {MAX_TOKENS}")
        x = tokens + self.positions[:steps].to(tokens.dtype)
        # A command with no real token (never in a dataset) reads its first slot, as the
        # GRU encoder does, so no softmax row is empty.
        first = torch.zeros_like(mask)
        first[:, 0] = True
        mask = mask | (first & ~mask.any(1, keepdim=True))
        heads, width = self.heads, dim // self.heads
        q, k, v = self.qkv(self.attention_norm(x)).chunk(3, dim=-1)
        q, k, v = (t.reshape(batch, steps, heads, width).transpose(1, 2) for t in (q, k, v))
        scores = q @ k.transpose(-1, -2) / math.sqrt(width)
        scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
        mixed = torch.softmax(scores, dim=-1) @ v
        x = x + self.out(mixed.transpose(1, 2).reshape(batch, steps, dim))
        x = x + self.feed_forward(self.feed_forward_norm(x))
        weights = mask.to(x.dtype).unsqueeze(-1)
        mean = (x * weights).sum(1) / weights.sum(1)
        peak = x.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(1)
        return torch.cat([mean, peak], dim=-1)
