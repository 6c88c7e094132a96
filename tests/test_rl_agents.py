"""SAC / DrQ-v2 / CSF updates: loss shapes and which parameters each loss reaches."""

from __future__ import annotations

import pytest
import torch

from any2policy.objectives.tsar import TSARConfig
from any2policy.rl.drqv2 import DrQV2Agent, DrQV2Config
from any2policy.rl.nets import RandomShiftsAug
from any2policy.rl.sac import SACAgent, SACConfig
from any2policy.rl.skills import SkillAgent, SkillAgentConfig

B, S, A = 8, 5, 3


def _transitions(obs_shape=(S,), dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    mk = (lambda: torch.randint(0, 255, (B, *obs_shape), generator=g, dtype=torch.uint8)) if dtype == torch.uint8 \
        else (lambda: torch.randn(B, *obs_shape, generator=g))
    return {"obs": mk(), "next_obs": mk(), "action": torch.rand(B, A, generator=g) * 2 - 1,
            "reward": torch.randn(B, generator=g), "discount": torch.full((B,), 0.99), "z": torch.nn.functional.normalize(torch.randn(B, 2, generator=g), dim=1)}


def _touched(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def _zero(*modules):
    for m in modules:
        for p in m.parameters():
            p.grad = None


def test_sac_critic_loss_does_not_touch_the_actor():
    agent = SACAgent(S, A, SACConfig(hidden=32))
    loss, m = agent.critic_loss(_transitions())
    assert loss.shape == () and set(m) == {"loss/critic", "q"}
    loss.backward()
    assert _touched(agent.critic) and not _touched(agent.actor) and agent.log_alpha.grad is None
    assert not any(p.requires_grad for p in agent.critic_target.parameters())


def test_sac_actor_loss_reaches_actor_not_encoder():
    agent = SACAgent(S, A, SACConfig(hidden=32, feature_dim=16), TSARConfig(seq_len=4, d_model=16))
    loss, logp, _ = agent.actor_loss(_transitions())
    assert logp.shape == (B,)
    loss.backward()
    assert _touched(agent.actor) and not _touched(agent.encoder)  # the actor sees sg(h)
    _zero(agent)
    agent.alpha_loss(logp).backward()
    assert agent.log_alpha.grad is not None and not _touched(agent.actor)


def test_tsar_loss_never_reaches_the_ema_target_and_target_moves_by_ema():
    agent = SACAgent(S, A, SACConfig(hidden=32, feature_dim=16), TSARConfig(seq_len=4, d_model=16))
    tsar = agent.tsar
    seq = {"obs": torch.randn(B, 5, S), "action": torch.rand(B, 4, A), "reward": torch.randn(B, 4)}
    loss, m = tsar.loss(seq)
    assert loss.shape == () and {"tsar/state_nce", "tsar/action_mse", "tsar/reward_mse"} <= set(m)
    loss.backward()
    assert _touched(tsar.state_encoder) and _touched(tsar.action_encoder) and _touched(tsar.transformer)
    assert all(p.grad is None for p in tsar.target_encoder.parameters())
    assert not _touched(agent.actor) and not _touched(agent.critic)
    assert tsar.state_encoder is agent.encoder  # the representation the actor and critic use
    before = [p.clone() for p in tsar.target_encoder.parameters()]
    with torch.no_grad():
        for p in tsar.state_encoder.parameters():
            p.add_(1.0)
    tsar.update_target()
    for b, t, o in zip(before, tsar.target_encoder.parameters(), tsar.state_encoder.parameters()):
        torch.testing.assert_close(t, 0.95 * b + 0.05 * o)


def test_drqv2_critic_trains_encoder_actor_does_not():
    agent = DrQV2Agent((9, 84, 84), A, DrQV2Config(hidden=32, feature_dim=8))
    loss, h, _ = agent.critic_loss(_transitions((9, 84, 84), torch.uint8), std=0.5)
    assert h.shape == (B, agent.encoder.repr_dim) == (B, 32 * 35 * 35)
    loss.backward()
    assert _touched(agent.encoder) and _touched(agent.critic) and not _touched(agent.actor)
    _zero(agent)
    loss_pi, _ = agent.actor_loss(h, std=0.5)
    loss_pi.backward()
    assert _touched(agent.actor) and not _touched(agent.encoder)
    assert agent.std(0) == 1.0 and agent.std(10**9) == pytest.approx(agent.cfg.std_end)


def test_random_shift_is_an_integer_translation_within_pad():
    torch.manual_seed(0)
    img = torch.zeros(1, 1, 16, 16)
    img[0, 0, 8, 8] = 1.0
    out = RandomShiftsAug(pad=4)(img.repeat(64, 1, 1, 1))
    assert out.shape == (64, 1, 16, 16)
    peaks = [divmod(int(o.argmax()), 16) for o in out]
    assert all(abs(r - 8) <= 4 and abs(c - 8) <= 4 for r, c in peaks)
    assert torch.allclose(out.amax(dim=(1, 2, 3)), torch.ones(64))  # shifted, not blurred
    assert len(set(peaks)) > 10


def test_csf_losses_reach_only_their_networks():
    agent = SkillAgent(S, A, SkillAgentConfig(hidden=32, skill_dim=2))
    b = _transitions()
    negatives = torch.nn.functional.normalize(torch.randn(256, 2), dim=1)
    from any2policy.objectives import csf

    loss_phi, _ = csf.representation_loss(agent.delta(b["obs"], b["next_obs"]), b["z"], negatives)
    loss_phi.backward()
    assert _touched(agent.phi) and not _touched(agent.psi) and not _touched(agent.actor)
    _zero(agent)
    with torch.no_grad():
        delta = agent.delta(b["obs"], b["next_obs"])
    sz = torch.cat([b["obs"], b["z"]], 1)
    psi = agent.psi(sz, b["action"])
    assert psi.shape == (2, B, 2)  # twin heads, out dim = skill dim
    y = csf.successor_feature_target(delta, agent.psi_target(sz, b["action"]), b["z"], 0.99)
    assert y.shape == (B, 2)
    csf.successor_feature_loss(psi, y).backward()
    assert _touched(agent.psi) and not _touched(agent.phi) and not _touched(agent.actor)
    assert all(p.grad is None for p in agent.psi_target.parameters())


def test_csf_sf_target_picks_the_smaller_head_per_sample():
    from any2policy.objectives import csf

    z = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    psi_next = torch.tensor([[[1.0, 5.0], [0.0, 3.0]], [[2.0, 0.0], [9.0, 1.0]]])  # [2 heads, B=2, d=2]
    y = csf.successor_feature_target(torch.zeros(2, 2), psi_next, z, gamma=1.0)
    torch.testing.assert_close(y, torch.tensor([[1.0, 5.0], [9.0, 1.0]]))
    delta = torch.tensor([[1.0, 0.0]])
    assert csf.feature_delta(torch.ones(1, 2), torch.full((1, 2), 3.0)).tolist() == [[2.0, 2.0]]
    assert csf.feature_delta(torch.ones(1, 2), torch.full((1, 2), 3.0), "state").tolist() == [[3.0, 3.0]]
    assert float(csf.intrinsic_reward(delta, z[:1])) == 1.0


def test_drqv2_noisy_actions_pass_the_gradient_through_the_clamp():
    """A noisy action past +-1 is clamped in value but not in gradient (DrQ-v2's TruncatedNormal): with
    a plain clamp ~half of the actor's samples near a saturated mean gave it no gradient."""
    agent = DrQV2Agent((9, 84, 84), 2, DrQV2Config(hidden=16, feature_dim=8))
    mu = torch.tensor([[0.95, -0.99]] * 256, requires_grad=True)
    a = agent._noisy(mu, 0.5, 0.3)
    assert float(a.abs().max()) < 1.0 and bool((a.abs() > 0.999).any())
    a.sum().backward()
    torch.testing.assert_close(mu.grad, torch.ones_like(mu))


def test_csf_sf_target_does_not_bootstrap_past_a_terminal_state():
    from any2policy.objectives import csf

    z = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    psi_next = torch.ones(2, 2, 2)
    delta = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    y = csf.successor_feature_target(delta, psi_next, z, torch.tensor([0.99, 0.0]))  # the replay's γ·d
    torch.testing.assert_close(y, torch.tensor([[1.49, 1.49], [0.5, 0.5]]))
