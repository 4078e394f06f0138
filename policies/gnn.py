"""Graph-attention team policy (GATv2) and a centralized critic, dense and masked.

Per robot ``r`` (paper, Sec. IV-C, eq. 2)::

    a_r ~ g(a | {o_r'}_{r' in N_r}, x_r)

Every robot encodes its own observation and conditioning vector (its copy of the frozen
GRU's hidden state ``x_r``) into a node feature ``h_r``; one GATv2 layer (Brody, Alon and
Yahav, "How attentive are graph attention networks?", ICLR 2022) attends over ``N_r`` and
``r`` itself, with the relative neighbour position as an edge feature::

    s_rj   = a . LeakyReLU(W_l h_j + W_r h_r + W_e (p_j - p_r))
    alpha  = softmax_j over {j in N_r} u {r}
    m_r    = sum_j alpha_rj (W_l h_j + W_e (p_j - p_r))

and a small MLP head maps ``[h_r ; m_r]`` to the mean of a diagonal Gaussian over the
velocity command (state-independent log-std).

Why dense and not ``torch_geometric``: teams have 3-12 robots, so the graph is an
``(n_agents, n_agents)`` boolean mask and the whole layer is a handful of batched matmuls
over ``(B, N, N, d)``; a sparse edge-list library pays gather/scatter and index
bookkeeping per call that dominates at this size (and ``torch_geometric`` is not
installed). ``bench/policy.py`` reports the measured time of this dense layer.

The critic is the same architecture on the *complete* graph (every robot sees every
robot) and outputs one value per robot: centralized training, decentralized actors
(MAPPO, Yu et al. 2022).

Examples:
    >>> import torch
    >>> cfg = GNNConfig(hidden=16, head_hidden=(16,))
    >>> policy = TeamPolicy(obs_dim=5, cond_dim=3, config=cfg)
    >>> obs, cond = torch.zeros(2, 4, 5), torch.zeros(2, 4, 3)
    >>> adjacency = torch.ones(2, 4, 4, dtype=torch.bool)
    >>> mean, log_std = policy.actor(obs, cond, adjacency)
    >>> tuple(mean.shape), tuple(policy.critic(obs, cond).shape)
    ((2, 4, 2), (2, 4))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["DenseGATv2", "GNNConfig", "GNNError", "TeamGNN", "TeamPolicy", "point"]


class GNNError(ValueError):
    """A GNN configuration or input is invalid; the message names it."""


@dataclass(frozen=True)
class GNNConfig:
    """Shape of the team policy and critic (saved as JSON beside every checkpoint)."""

    hidden: int = 64
    """Width of the node features ``h_r`` and of the attention layer."""
    head_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the MLP head after attention."""
    cond_hidden: int = 32
    """The conditioning vector ``x_r`` is first projected to this width (0: used raw)."""
    film: bool = True
    """Condition multiplicatively (FiLM, Perez et al. 2018): ``h = tanh(W o * (1 + g(x)) +
    b(x))``; selecting which observed target to follow from ``x_r`` is a gating of the
    observation, which concatenation alone learned far more slowly."""
    negative_slope: float = 0.2
    """LeakyReLU slope inside the GATv2 scores."""
    initial_log_std: float = -0.5
    """Initial log standard deviation of the Gaussian action distribution."""
    action_dim: int = 2
    """Size of one robot's action (a planar velocity command)."""
    action_gain: float = 1.0
    """Environment command = ``action_gain * action`` (the scenario clips it to norm 1):
    a gain above 1 lets a small mean already mean full speed, so the deterministic policy
    does not crawl where the stochastic one was pushed along by its noise."""
    position_slice: tuple[int, int] = (0, 2)
    """Columns of a robot's observation holding its own position (for edge features)."""
    actor_ignores: tuple[int, ...] = (2, 3)
    """Observation columns the actor never reads (its input weights on them are held at
    zero; the critic still reads them). Default: the robot's own velocity, which is
    its last command: an actor that reads it learns to repeat itself, and its
    deterministic mean then decays to a standstill short of the target."""

    target_columns: tuple[int, ...] = ()
    """First column of every 2-d relative target position in a robot's observation the
    actor may point at (empty: a plain MLP head). With targets, the actor's mean is
    ``sum_k softmax(l)_k d_k + u``: attention logits ``l`` and a residual ``u`` from the
    head, ``d_k`` the direction to target ``k`` (unit length beyond ``target_slowdown``).
    The actor still picks the target from ``x_r`` (observations list every candidate);
    what it no longer has to learn from reward is how to steer toward a chosen point."""
    target_slowdown: float = 0.05
    """Metres: the pointing direction shrinks linearly inside this distance of a target."""
    pointer_sampling: bool = True
    """With ``target_columns`` (no effect without): the training distribution
    (:meth:`TeamPolicy.distribution`) is the mixture ``sum_k softmax(l)_k N(u + d_k,
    sigma)``: each sampled action heads for one target drawn from the softmax, so PPO
    tries the targets the softmax has settled away from. Around the mean alone (False:
    the Gaussian around ``sum_k softmax(l)_k d_k + u``) the noise never brought a robot
    to them, and multi-room seeds never learnt the first switch. The deterministic
    action, the mixture's mean, is the same function, so export and the robot
    controllers are unchanged. Measured from scratch (2026-12-24): eight training seeds
    of multi-room and retrieve-the-flag with it all validate at >= 95% in every
    configuration or task; three of eight without it left one below 10%. The shipped
    multi-room policy and the first four search-and-rescue stages were trained without."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_columns", tuple(int(i) for i in self.target_columns))
        if any(i < 0 for i in self.target_columns) or self.target_slowdown <= 0:
            raise GNNError(
                f"GNNConfig.target_columns must be >= 0 and target_slowdown > 0: "
                f"{self.target_columns}, {self.target_slowdown}"
            )
        object.__setattr__(self, "head_hidden", tuple(int(h) for h in self.head_hidden))
        object.__setattr__(self, "position_slice", tuple(int(i) for i in self.position_slice))
        object.__setattr__(self, "actor_ignores", tuple(int(i) for i in self.actor_ignores))
        if any(i < 0 for i in self.actor_ignores):
            raise GNNError(f"GNNConfig.actor_ignores must be columns >= 0: {self.actor_ignores}")
        for name in ("hidden", "action_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise GNNError(f"GNNConfig.{name} must be a positive int, got {value!r}")
        if not isinstance(self.cond_hidden, int) or self.cond_hidden < 0:
            raise GNNError(f"GNNConfig.cond_hidden must be an int >= 0, got {self.cond_hidden!r}")
        if any(h < 1 for h in self.head_hidden):
            raise GNNError(f"GNNConfig.head_hidden must be positive, got {self.head_hidden}")
        low, high = self.position_slice
        if high - low != 2 or low < 0:
            raise GNNError(f"GNNConfig.position_slice must span 2 columns, got {(low, high)}")


class DenseGATv2(nn.Module):
    """One single-head GATv2 layer over a dense boolean adjacency (self-loops added).

    Args:
        dim: node feature width (in and out).
        edge_dim: width of the edge features (relative positions: 2).
        negative_slope: LeakyReLU slope of the scores.
    """

    def __init__(self, dim: int, edge_dim: int = 2, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.source = nn.Linear(dim, dim)
        self.target = nn.Linear(dim, dim, bias=False)
        self.edge = nn.Linear(edge_dim, dim, bias=False)
        self.score = nn.Linear(dim, 1, bias=False)
        self.negative_slope = negative_slope

    def forward(
        self, h: torch.Tensor, relative: torch.Tensor, adjacency: torch.Tensor | None
    ) -> torch.Tensor:
        """Aggregate neighbour messages.

        Args:
            h: ``(B, N, dim)`` node features.
            relative: ``(B, N, N, edge_dim)`` edge features, ``[b, r, j] = p_j - p_r``.
            adjacency: ``(B, N, N)`` bool, ``[b, r, j]``: ``j`` is a neighbour of ``r``;
                None means the complete graph. The diagonal is always included.

        Returns:
            ``(B, N, dim)`` aggregated messages ``m_r``.
        """
        # Same maths as Linear layers on (B, N, N, .) tensors, computed as broadcasts: a
        # matmul with 1 or 2 columns, and a batched 1 x N by N x dim product, were most
        # of a PPO minibatch's time on one core.
        messages = self.source(h).unsqueeze(1) + self._edge(relative)  # (B, N_r, N_j, dim)
        hidden = nn.functional.leaky_relu(
            messages + self.target(h).unsqueeze(2), self.negative_slope
        )
        scores = (hidden * self.score.weight[0]).sum(-1)  # (B, N_r, N_j)
        if adjacency is not None:
            eye = torch.eye(h.shape[1], dtype=torch.bool, device=h.device)
            scores = scores.masked_fill(~(adjacency | eye), float("-inf"))
        alpha = torch.softmax(scores, dim=-1)
        return (alpha.unsqueeze(-1) * messages).sum(2)

    def _edge(self, relative: torch.Tensor) -> torch.Tensor:
        """``self.edge(relative)`` as a sum of broadcasts over the few edge columns."""
        weight = self.edge.weight  # (dim, edge_dim)
        out = relative[..., 0:1] * weight[:, 0]
        for k in range(1, weight.shape[1]):
            out = out + relative[..., k : k + 1] * weight[:, k]
        return out


class TeamGNN(nn.Module):
    """Encoder -> GATv2 -> MLP head, applied to every robot of every team at once.

    Args:
        obs_dim: size of one robot's observation.
        cond_dim: size of one robot's conditioning vector (0: unconditioned).
        out_dim: outputs per robot.
        config: the :class:`GNNConfig`.
    """

    def __init__(self, obs_dim: int, cond_dim: int, out_dim: int, config: GNNConfig) -> None:
        super().__init__()
        self.config = config
        self.cond_dim = cond_dim
        self.observation_dim = obs_dim
        if cond_dim:
            # cond -> (cond - cond_shift) * cond_scale before anything reads it (see
            # TeamPolicy.set_cond_normalization); the identity until set.
            self.register_buffer("cond_shift", torch.zeros(cond_dim))
            self.register_buffer("cond_scale", torch.ones(cond_dim))
        if cond_dim and config.cond_hidden:
            self.cond_projection: nn.Module = nn.Sequential(
                nn.Linear(cond_dim, config.cond_hidden), nn.Tanh()
            )
            cond_width = config.cond_hidden
        else:
            self.cond_projection = nn.Identity()
            cond_width = cond_dim
        self.film = bool(config.film and cond_dim)
        if self.film:
            self.observation = nn.Linear(obs_dim, config.hidden)
            self.modulation = nn.Linear(cond_width, 2 * config.hidden)
        else:
            self.encoder = nn.Sequential(nn.Linear(obs_dim + cond_width, config.hidden), nn.Tanh())
        self.attention = DenseGATv2(config.hidden, 2, config.negative_slope)
        layers: list[nn.Module] = []
        width = 2 * config.hidden
        for size in config.head_hidden:
            layers += [nn.Linear(width, size), nn.Tanh()]
            width = size
        self.pointer = bool(config.target_columns) and out_dim == config.action_dim == 2
        if self.pointer and max(config.target_columns) + 2 > obs_dim:
            raise GNNError(f"GNNConfig.target_columns {config.target_columns} exceed obs_dim")
        self.n_targets = len(config.target_columns) if self.pointer else 0
        layers.append(nn.Linear(width, out_dim + self.n_targets))
        self.head = nn.Sequential(*layers)
        if self.pointer:
            columns = torch.tensor([[c, c + 1] for c in config.target_columns])
            self.register_buffer("target_index", columns.reshape(-1), persistent=False)

    def fold_cond_normalization(self) -> None:
        """Fold ``cond_shift`` / ``cond_scale`` into the first layer that reads ``cond``
        (and reset them to the identity): the same function, with weights that every
        consumer reading ``cond_projection`` directly (numpy controller, onboard step, ONNX
        export) uses as they are."""
        if not self.cond_dim:
            return
        shift, scale = self.cond_shift.double(), self.cond_scale.double()
        if isinstance(self.cond_projection, nn.Sequential):
            layer, columns = self.cond_projection[0], slice(None)
        elif self.film:
            layer, columns = self.modulation, slice(None)
        else:  # plain encoder over [obs ; cond]
            layer, columns = self.encoder[0], slice(self.observation_dim, None)
        with torch.no_grad():
            weight = layer.weight.double()
            block = weight[:, columns] * scale
            layer.bias.copy_(layer.bias.double() - block @ shift)
            weight[:, columns] = block
            layer.weight.copy_(weight)
            self.cond_shift.zero_()
            self.cond_scale.fill_(1.0)

    def forward(
        self, obs: torch.Tensor, cond: torch.Tensor | None, adjacency: torch.Tensor | None
    ) -> torch.Tensor:
        """``obs (B, N, obs_dim)``, ``cond (B, N, cond_dim)`` or None, ``adjacency (B, N, N)``
        bool or None (complete graph) -> ``(B, N, out_dim)``."""
        out = self._head(obs, cond, adjacency)
        if not self.pointer:
            return out
        return point(out, obs, self.target_index, self.config.target_slowdown)

    def pointer_parts(
        self, obs: torch.Tensor, cond: torch.Tensor | None, adjacency: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The pointer head's ``(residual (B, N, 2), logits (B, N, K), directions (B, N, K,
        2))``: :meth:`forward` is ``residual + sum_k softmax(logits)_k directions_k``."""
        if not self.pointer:
            raise GNNError("pointer_parts needs a pointer head (GNNConfig.target_columns)")
        out = self._head(obs, cond, adjacency)
        return (
            out[..., :2],
            out[..., 2:],
            directions(obs, self.target_index, self.config.target_slowdown),
        )

    def _head(
        self, obs: torch.Tensor, cond: torch.Tensor | None, adjacency: torch.Tensor | None
    ) -> torch.Tensor:
        if self.cond_dim and cond is None:
            raise GNNError(f"this network needs a conditioning vector of size {self.cond_dim}")
        if self.cond_dim:
            cond = (cond - self.cond_shift) * self.cond_scale
        if self.film:
            scale, shift = self.modulation(self.cond_projection(cond)).chunk(2, dim=-1)
            h = torch.tanh(self.observation(obs) * (1.0 + scale) + shift)
        elif self.cond_dim:
            h = self.encoder(torch.cat([obs, self.cond_projection(cond)], dim=-1))
        else:
            h = self.encoder(obs)
        low, high = self.config.position_slice
        position = obs[..., low:high]
        relative = position.unsqueeze(1) - position.unsqueeze(2)  # [b, r, j] = p_j - p_r
        message = self.attention(h, relative, adjacency)
        out = self.head(torch.cat([h, nn.functional.elu(message)], dim=-1))
        if self.pointer and self.training:  # read by MAPPO's pointer-entropy bonus
            self.pointer_logits = out[..., 2:]
        return out


def directions(obs: torch.Tensor, target_index: torch.Tensor, slowdown: float) -> torch.Tensor:
    """``(..., K, 2)``: the direction to each target of ``obs (..., obs_dim)``, unit length
    beyond ``slowdown`` metres, shrinking linearly inside it."""
    targets = obs.index_select(-1, target_index).unflatten(-1, (-1, 2))  # (..., K, 2)
    return targets / targets.norm(dim=-1, keepdim=True).clamp_min(slowdown)


def point(out: torch.Tensor, obs: torch.Tensor, target_index: torch.Tensor, slowdown: float):
    """The pointer head: ``out (..., 2 + K)`` = residual and logits, ``obs (..., obs_dim)``
    -> ``(..., 2)`` = ``residual + sum_k softmax(logits)_k * d_k``."""
    weights = torch.softmax(out[..., 2:], dim=-1).unsqueeze(-1)
    return out[..., :2] + (weights * directions(obs, target_index, slowdown)).sum(-2)


class PointerMixture(torch.distributions.MixtureSameFamily):
    """``sum_k softmax(logits)_k N(residual + d_k, sigma)`` per robot
    (:attr:`GNNConfig.pointer_sampling`); event shape ``(2,)``. Its :meth:`entropy` is the
    Gaussian component's, a lower bound of the mixture's (which has no closed form)."""

    def __init__(self, residual, logits, directions, std) -> None:
        component = torch.distributions.Independent(
            torch.distributions.Normal(residual.unsqueeze(-2) + directions, std), 1
        )
        super().__init__(torch.distributions.Categorical(logits=logits), component)

    def entropy(self) -> torch.Tensor:
        return self.component_distribution.base_dist.entropy()[..., 0, :].sum(-1)


class TeamPolicy(nn.Module):
    """Decentralized GATv2 actor plus centralized GATv2 critic (MAPPO).

    Args:
        obs_dim: size of one robot's observation.
        cond_dim: size of the conditioning vector ``x_r`` (0 for unconditioned baselines).
        config: the :class:`GNNConfig`.
    """

    def __init__(self, obs_dim: int, cond_dim: int, config: GNNConfig | None = None) -> None:
        super().__init__()
        self.config = config or GNNConfig()
        self.obs_dim, self.cond_dim = int(obs_dim), int(cond_dim)
        self.actor_net = TeamGNN(obs_dim, cond_dim, self.config.action_dim, self.config)
        self.critic_net = TeamGNN(obs_dim, cond_dim, 1, self.config)
        self._ignore_inputs(self.config.actor_ignores)
        self.log_std = nn.Parameter(
            torch.full((self.config.action_dim,), self.config.initial_log_std)
        )
        with torch.no_grad():  # small initial actions: PPO's usual last-layer scaling
            self.actor_net.head[-1].weight.mul_(0.01)
            self.actor_net.head[-1].bias.zero_()

    def set_cond_normalization(self, shift, scale) -> None:
        """Both networks read ``(cond - shift) * scale``: per-dimension statistics of the
        GRU states the policy will see. A GRU's hidden state is near-saturated (+-1 in
        every dimension of a compiled one) and tasks differ in a few dimensions, so the raw
        state drives ``cond_projection``'s tanh deep into saturation, where the policy
        cannot tell the tasks apart."""
        shift = torch.as_tensor(shift, dtype=torch.float32).reshape(self.cond_dim)
        scale = torch.as_tensor(scale, dtype=torch.float32).reshape(self.cond_dim)
        for net in (self.actor_net, self.critic_net):
            net.cond_shift.copy_(shift)
            net.cond_scale.copy_(scale)

    def fold_cond_normalization(self) -> None:
        """:meth:`TeamGNN.fold_cond_normalization` on both networks."""
        self.actor_net.fold_cond_normalization()
        self.critic_net.fold_cond_normalization()

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As :meth:`torch.nn.Module.load_state_dict`; checkpoints written before the
        conditioning normalization existed load with the identity."""
        state = dict(state_dict)
        for key, value in self.state_dict().items():
            if key.endswith((".cond_shift", ".cond_scale")) and key not in state:
                state[key] = value.clone()
        return super().load_state_dict(state, strict=strict, assign=assign)

    def _ignore_inputs(self, columns: tuple[int, ...]) -> None:
        """Zero the actor's input weights on ``columns`` and keep them zero (zero gradient:
        Adam then never moves them). Kept in the weights themselves, so every consumer of
        the weights (numpy controller, ONNX export) ignores the columns too."""
        if not columns:
            return
        if max(columns) >= self.obs_dim:
            raise GNNError(f"GNNConfig.actor_ignores {columns} exceeds obs_dim {self.obs_dim}")
        net = self.actor_net
        weight = net.observation.weight if net.film else net.encoder[0].weight
        mask = torch.ones_like(weight)
        mask[:, list(columns)] = 0.0
        with torch.no_grad():
            weight.mul_(mask)
        weight.register_hook(lambda grad: grad * mask)

    def actor(
        self, obs: torch.Tensor, cond: torch.Tensor | None, adjacency: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)``: ``(B, N, action_dim)`` and ``(action_dim,)``."""
        return self.actor_net(obs, cond, adjacency), self.log_std

    def critic(self, obs: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        """``(B, N)`` normalized values from the whole team's observations (complete graph)."""
        return self.critic_net(obs, cond, None).squeeze(-1)

    def distribution(
        self, obs: torch.Tensor, cond: torch.Tensor | None, adjacency: torch.Tensor | None
    ) -> torch.distributions.Distribution:
        """The training action distribution: batch shape ``(B, N)``, event shape
        ``(action_dim,)`` (``log_prob`` and ``entropy`` are per robot). A diagonal Gaussian
        around :meth:`actor`'s mean, or with :attr:`GNNConfig.pointer_sampling` the
        :class:`PointerMixture` over the targets (whose mean is the same)."""
        if self.config.pointer_sampling and self.actor_net.pointer:
            residual, logits, toward = self.actor_net.pointer_parts(obs, cond, adjacency)
            return PointerMixture(residual, logits, toward, self.log_std.exp())
        mean, log_std = self.actor(obs, cond, adjacency)
        normal = torch.distributions.Normal(mean, log_std.exp().expand_as(mean))
        return torch.distributions.Independent(normal, 1)

    def to_command(self, action: torch.Tensor) -> torch.Tensor:
        """The scenario command for ``action (B, N, action_dim)``: ``action_gain * action``."""
        return action * self.config.action_gain

    def act(
        self,
        obs: torch.Tensor,
        cond: torch.Tensor | None,
        adjacency: torch.Tensor | None,
        deterministic: bool = False,
    ) -> torch.Tensor:
        """``(B, N, action_dim)`` actions (the mean when ``deterministic``)."""
        mean, log_std = self.actor(obs, cond, adjacency)
        if deterministic:
            return mean
        return mean + log_std.exp() * torch.randn_like(mean)
