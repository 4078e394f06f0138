"""Tests of the dense GATv2 team policy (teamdfa.policies.gnn)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.policies.gnn import GNNConfig, GNNError, TeamPolicy

torch.set_num_threads(1)


def _policy(obs_dim=6, cond_dim=3, seed=0):
    torch.manual_seed(seed)
    policy = TeamPolicy(obs_dim, cond_dim, GNNConfig(hidden=16, head_hidden=(16,)))
    with torch.no_grad():  # undo the small-output init so differences are visible
        policy.actor_net.head[-1].weight.normal_()
    return policy


def test_shapes_and_distribution():
    policy = _policy()
    obs, cond = torch.randn(5, 4, 6), torch.randn(5, 4, 3)
    adjacency = torch.rand(5, 4, 4) < 0.5
    mean, log_std = policy.actor(obs, cond, adjacency)
    assert mean.shape == (5, 4, 2) and log_std.shape == (2,)
    assert policy.critic(obs, cond).shape == (5, 4)
    assert policy.distribution(obs, cond, adjacency).sample().shape == (5, 4, 2)
    assert torch.equal(policy.act(obs, cond, adjacency, deterministic=True), mean)


@settings(max_examples=12, deadline=None)
@given(n=st.integers(2, 6), seed=st.integers(0, 1000), data=st.data())
def test_output_depends_only_on_neighbours(n, seed, data):
    """Changing a non-neighbour's observation leaves a robot's action unchanged."""
    policy = _policy(seed=seed % 7)
    generator = torch.Generator().manual_seed(seed)
    obs, cond = torch.randn(1, n, 6, generator=generator), torch.randn(1, n, 3, generator=generator)
    adjacency = torch.rand(1, n, n, generator=generator) < 0.5
    adjacency = adjacency | adjacency.transpose(1, 2)
    adjacency &= ~torch.eye(n, dtype=torch.bool)
    r = data.draw(st.integers(0, n - 1))
    others = [j for j in range(n) if j != r and not adjacency[0, r, j]]
    before = policy.actor(obs, cond, adjacency)[0][0, r]
    if others:
        changed = obs.clone()
        changed[0, others] += 3.0
        after = policy.actor(changed, cond, adjacency)[0][0, r]
        assert torch.allclose(before, after, atol=1e-6)
    neighbours = [j for j in range(n) if adjacency[0, r, j]]
    if neighbours:
        changed = obs.clone()
        changed[0, neighbours] += 3.0
        after = policy.actor(changed, cond, adjacency)[0][0, r]
        assert not torch.allclose(before, after, atol=1e-6)


@settings(max_examples=10, deadline=None)
@given(n=st.integers(2, 6), seed=st.integers(0, 1000))
def test_permutation_equivariance(n, seed):
    policy = _policy()
    generator = torch.Generator().manual_seed(seed)
    obs, cond = torch.randn(2, n, 6, generator=generator), torch.randn(2, n, 3, generator=generator)
    adjacency = torch.rand(2, n, n, generator=generator) < 0.5
    perm = torch.randperm(n, generator=generator)
    mean = policy.actor(obs, cond, adjacency)[0]
    permuted = policy.actor(obs[:, perm], cond[:, perm], adjacency[:, perm][:, :, perm])[0]
    assert torch.allclose(mean[:, perm], permuted, atol=1e-5)
    value = policy.critic(obs, cond)
    assert torch.allclose(value[:, perm], policy.critic(obs[:, perm], cond[:, perm]), atol=1e-5)


def test_team_size_generalizes():
    policy = _policy()
    for n in (3, 6, 12):
        mean, _ = policy.actor(torch.randn(1, n, 6), torch.randn(1, n, 3), None)
        assert mean.shape == (1, n, 2) and torch.isfinite(mean).all()


def test_bad_config_and_missing_condition():
    with pytest.raises(GNNError, match="hidden"):
        GNNConfig(hidden=0)
    with pytest.raises(GNNError, match="position_slice"):
        GNNConfig(position_slice=(0, 3))
    policy = _policy()
    with pytest.raises(GNNError, match="conditioning"):
        policy.actor(torch.zeros(1, 2, 6), None, None)


@pytest.mark.parametrize(
    "overrides", [{}, {"film": False}, {"cond_hidden": 0}, {"cond_hidden": 0, "film": False}]
)
def test_folding_the_cond_normalization_keeps_the_function(overrides):
    torch.manual_seed(0)
    obs_dim, cond_dim = 6, 5
    policy = TeamPolicy(obs_dim, cond_dim, GNNConfig(hidden=8, head_hidden=(8,), **overrides))
    policy.set_cond_normalization(torch.randn(cond_dim), torch.rand(cond_dim) + 0.5)
    obs, cond = torch.randn(2, 3, obs_dim), 3 * torch.randn(2, 3, cond_dim)
    with torch.no_grad():
        before = policy.actor(obs, cond, None)[0], policy.critic(obs, cond)
        raw = policy.actor_net.cond_projection  # a consumer reading the layer directly
        policy.fold_cond_normalization()
        after = policy.actor(obs, cond, None)[0], policy.critic(obs, cond)
    for b, a in zip(before, after, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert policy.actor_net.cond_projection is raw
    assert torch.equal(policy.actor_net.cond_shift, torch.zeros(cond_dim))


def test_a_checkpoint_without_cond_normalization_loads_as_the_identity():
    policy = TeamPolicy(6, 5, GNNConfig(hidden=8, head_hidden=(8,)))
    old = {k: v for k, v in policy.state_dict().items() if "cond_s" not in k}
    fresh = TeamPolicy(6, 5, GNNConfig(hidden=8, head_hidden=(8,)))
    fresh.load_state_dict(old)
    assert torch.equal(fresh.critic_net.cond_scale, torch.ones(5))
    with pytest.raises(RuntimeError):
        fresh.load_state_dict({k: v for k, v in old.items() if "log_std" not in k})


def _pointer_policy(sampling: bool):
    torch.manual_seed(0)
    cfg = GNNConfig(
        hidden=8,
        head_hidden=(8,),
        target_columns=(4, 6, 8),
        actor_ignores=(2, 3),
        pointer_sampling=sampling,
    )
    return TeamPolicy(11, 3, cfg)


def test_pointer_mixture_has_the_deterministic_action_as_its_mean():
    policy = _pointer_policy(True)
    with torch.no_grad():
        policy.actor_net.head[-1].weight.normal_()  # spread the softmax
    obs, cond = torch.randn(4, 3, 11), torch.randn(4, 3, 3)
    dist = policy.distribution(obs, cond, None)
    mean, _ = policy.actor(obs, cond, None)
    torch.testing.assert_close(dist.mean, mean)
    assert dist.batch_shape == (4, 3) and dist.event_shape == (2,)
    # log p(a) = logsumexp_k(log softmax_k + log N(a; u + d_k, sigma)), by hand
    residual, logits, toward = policy.actor_net.pointer_parts(obs, cond, None)
    action = dist.sample()
    std = policy.log_std.exp()
    component = torch.distributions.Normal(residual.unsqueeze(-2) + toward, std)
    by_hand = torch.logsumexp(
        torch.log_softmax(logits, -1) + component.log_prob(action.unsqueeze(-2)).sum(-1), -1
    )
    torch.testing.assert_close(dist.log_prob(action), by_hand)
    assert dist.entropy().shape == (4, 3)


def test_pointer_sampling_heads_for_one_target_drawn_from_the_softmax():
    policy = _pointer_policy(True)
    with torch.no_grad():
        head = policy.actor_net.head[-1]
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0, 0.0, 0.0, math.log(3.0), -30.0]))  # 1:3:0
    policy.log_std.data.fill_(-4.0)
    obs = torch.zeros(1, 1, 11)
    obs[0, 0, 4:6] = torch.tensor([2.0, 0.0])  # target 0 to the east
    obs[0, 0, 6:8] = torch.tensor([0.0, 2.0])  # target 1 to the north
    samples = policy.distribution(obs.expand(4000, 1, 11), torch.zeros(4000, 1, 3), None).sample()
    east = (samples[:, 0] - torch.tensor([1.0, 0.0])).norm(dim=-1) < 0.1
    north = (samples[:, 0] - torch.tensor([0.0, 1.0])).norm(dim=-1) < 0.1
    assert (east | north).all()
    assert abs(float(north.float().mean()) - 0.75) < 0.03
    # The plain Gaussian sits between them, where no target is.
    plain = _pointer_policy(False)
    plain.load_state_dict(policy.state_dict())
    middle = plain.distribution(obs, torch.zeros(1, 1, 3), None).mean[0, 0]
    torch.testing.assert_close(middle, torch.tensor([0.25, 0.75]), atol=1e-4, rtol=0)


def test_without_a_pointer_head_the_distribution_is_the_gaussian():
    torch.manual_seed(0)
    policy = TeamPolicy(11, 3, GNNConfig(hidden=8, head_hidden=(8,), pointer_sampling=True))
    obs, cond = torch.randn(4, 3, 11), torch.randn(4, 3, 3)
    dist = policy.distribution(obs, cond, None)
    mean, log_std = policy.actor(obs, cond, None)
    normal = torch.distributions.Normal(mean, log_std.exp())
    action = dist.sample()
    torch.testing.assert_close(dist.log_prob(action), normal.log_prob(action).sum(-1))
    torch.testing.assert_close(dist.entropy(), normal.entropy().sum(-1))
