"""The replay buffer keeps whole task sequences so the current encoder can recompute contexts."""

import numpy as np
import torch
from helpers import LineEnv

from kshot_paper.networks import ContextEncoder
from kshot_paper.replay import SequenceReplay, bootstrap_inputs, concat_phases
from kshot_paper.sampler import EncoderContext, Phase, PhaseSpec, sample_phase


def _phase(envs, encoder, episodes=2, horizon=5, seed=0, clock=None):
    g = torch.Generator().manual_seed(seed)
    src = EncoderContext(encoder)
    ctx, state = src.initial(len(envs))

    def act(obs, c, eps):
        a = torch.tanh(eps)
        return a, torch.zeros(len(obs)), eps

    seeds = np.arange(episodes * len(envs)).reshape(episodes, len(envs))
    spec = PhaseSpec(episodes, horizon, seeds, lambda n: torch.randn(n, 1, generator=g),
                     clock=clock)
    return sample_phase(envs, act, src, state, ctx, spec)


def test_sampler_contexts_equal_the_sequence_encoding_of_the_compacted_replay():
    """What the agent acted on (step path) is what training recomputes (sequence path), also
    when one task terminates early and its remaining slots are compacted out."""
    torch.manual_seed(0)
    enc = ContextEncoder(2, 1, context_dim=4, embed_dim=5)
    envs = [LineEnv(), LineEnv(limit=0.3), LineEnv()]
    phase, _, _ = _phase(envs, enc)
    assert not phase.valid[1].all() and phase.valid[0].all()
    replay = SequenceReplay(10, phase.obs.shape[1], 2, 1, 1)
    replay.add(concat_phases(phase), np.zeros((3, 1), np.float32))
    batch = {k: torch.from_numpy(getattr(replay, k)[:3]) for k in ("obs", "act", "rew",
                                                                   "next_obs")}
    lengths = torch.from_numpy(replay.lengths[:3])
    with torch.no_grad():
        ctx = enc.sequence(batch["obs"], batch["act"], batch["rew"], batch["next_obs"], lengths)
    for i in range(3):
        acted = phase.context[i][phase.valid[i]]
        torch.testing.assert_close(ctx[i, : lengths[i]], acted, atol=1e-6, rtol=1e-5)


def test_sequence_clock_appends_the_fraction_of_the_sequence_left():
    """The clock counts down over the whole task sequence (here 2 earlier steps of 12), the
    environment's part of the observation is what it was without the clock, and s' carries the
    clock of the next slot, also across an episode's end."""
    torch.manual_seed(0)
    envs = [LineEnv(), LineEnv()]
    plain, _, _ = _phase(envs, ContextEncoder(2, 1, context_dim=3, embed_dim=3))
    torch.manual_seed(0)
    timed, _, _ = _phase(envs, ContextEncoder(3, 1, context_dim=3, embed_dim=3),
                         clock=(2, 12))
    assert timed.obs.shape[-1] == plain.obs.shape[-1] + 1
    torch.testing.assert_close(timed.obs[..., :-1], plain.obs)
    torch.testing.assert_close(timed.next_obs[..., :-1], plain.next_obs)
    expected = (12 - 2 - torch.arange(10.0)) / 12
    for i in range(2):
        torch.testing.assert_close(timed.obs[i, :, -1], expected)
        torch.testing.assert_close(timed.next_obs[i, :, -1], expected - 1 / 12)


def test_compaction_keeps_valid_transitions_in_order_and_zero_pads():
    enc = ContextEncoder(2, 1, context_dim=3, embed_dim=3)
    phase, _, _ = _phase([LineEnv(limit=0.2), LineEnv()], enc)
    replay = SequenceReplay(4, phase.obs.shape[1], 2, 1, 1)
    replay.add(concat_phases(phase), np.ones((2, 1), np.float32))
    n0 = int(phase.valid[0].sum())
    assert replay.lengths[0] == n0 < phase.obs.shape[1]
    np.testing.assert_array_equal(replay.obs[0, :n0], phase.obs[0][phase.valid[0]].numpy())
    assert not replay.obs[0, n0:].any()


def test_episode_end_marks_the_last_valid_step_of_each_episode():
    enc = ContextEncoder(2, 1, context_dim=3, embed_dim=3)
    phase, _, _ = _phase([LineEnv(limit=0.2), LineEnv()], enc, episodes=2, horizon=5)
    seqs = concat_phases(phase)
    for i in range(2):
        v = phase.valid[i].view(2, 5)
        ends = seqs["episode_end"][i].view(2, 5)
        for e in range(2):
            last = int(torch.nonzero(v[e]).max())
            assert ends[e].nonzero().flatten().tolist() == [last]


def test_bootstrap_across_episodes_uses_the_next_episodes_first_state():
    """Eq. (9)'s V̂(s'|·): within an episode s' = s_{t+1}; at a trial episode's end the task's
    sequence continues, so the bootstrap state is the next episode's first state."""
    obs = torch.arange(6.0).view(1, 6, 1)
    batch = {"obs": obs, "next_obs": obs + 0.5,
             "terminated": torch.tensor([[False, False, True, False, False, False]]),
             "episode_end": torch.tensor([[False, False, True, False, False, True]]),
             "lengths": torch.tensor([6])}
    boot, not_done = bootstrap_inputs(batch, across_episodes=True)
    assert boot[0, :, 0].tolist() == [0.5, 1.5, 3.0, 3.5, 4.5, 5.5]
    assert not_done[0].tolist() == [1, 1, 1, 1, 1, 1]
    boot, not_done = bootstrap_inputs(batch, across_episodes=False)
    assert boot[0, :, 0].tolist() == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    assert not_done[0].tolist() == [1, 1, 0, 1, 1, 1]


def test_finite_horizon_ends_the_mdp_at_its_last_step_only():
    """With the remaining time in the observation the horizon is part of the task: the MDP's
    last step (the sequence's with across-episode bootstrapping, each episode's without) is
    terminal; a termination elsewhere still is, and padding after the length is not touched."""
    obs = torch.arange(7.0).view(1, 7, 1)
    batch = {"obs": obs, "next_obs": obs + 0.5,
             "terminated": torch.tensor([[False, True, False, False, False, False, False]]),
             "episode_end": torch.tensor([[False, True, False, True, False, True, False]]),
             "lengths": torch.tensor([6])}
    _, not_done = bootstrap_inputs(batch, across_episodes=True, finite_horizon=True)
    assert not_done[0].tolist() == [1, 1, 1, 1, 1, 0, 1]
    _, not_done = bootstrap_inputs(batch, across_episodes=False, finite_horizon=True)
    assert not_done[0].tolist() == [1, 0, 1, 0, 1, 0, 1]
    _, truncated = bootstrap_inputs(batch, across_episodes=True)
    assert truncated[0, 5] == 1  # the default: a time-limit truncation, bootstrapped


def test_replay_ring_buffer_overwrites_oldest_and_round_trips_state():
    replay = SequenceReplay(2, 3, 1, 1, 1)
    for k in range(3):
        seqs = {"obs": torch.full((1, 3, 1), float(k)), "act": torch.zeros(1, 3, 1),
                "rew": torch.zeros(1, 3), "next_obs": torch.zeros(1, 3, 1),
                "valid": torch.ones(1, 3, dtype=torch.bool),
                "terminated": torch.zeros(1, 3, dtype=torch.bool),
                "episode_end": torch.zeros(1, 3, dtype=torch.bool),
                "is_test": torch.zeros(1, 3, dtype=torch.bool)}
        replay.add(seqs, np.zeros((1, 1), np.float32))
    assert len(replay) == 2 and sorted(replay.obs[:, 0, 0].tolist()) == [1.0, 2.0]
    other = SequenceReplay(2, 3, 1, 1, 1)
    other.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(other.obs, replay.obs)
    assert other.cursor == replay.cursor


def test_returns_to_go_are_per_episode():
    rew = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    ph = Phase(obs=torch.zeros(1, 4, 1), act=torch.zeros(1, 4, 1), rew=rew,
               next_obs=torch.zeros(1, 4, 1), eps=torch.zeros(1, 4, 1),
               pre_tanh=torch.zeros(1, 4, 1), context=torch.zeros(1, 4, 1),
               valid=torch.ones(1, 4, dtype=torch.bool),
               terminated=torch.zeros(1, 4, dtype=torch.bool), episodes=2, horizon=2)
    assert ph.returns_to_go().tolist() == [[3.0, 2.0, 7.0, 4.0]]
    assert ph.episode_returns().tolist() == [[3.0, 7.0]]


def _filled_replay(limits=(0.2, None, 0.5)):
    enc = ContextEncoder(2, 1, context_dim=3, embed_dim=3)
    phase, _, _ = _phase([LineEnv(limit=x) for x in limits], enc, episodes=3, horizon=5)
    replay = SequenceReplay(8, phase.obs.shape[1], 2, 1, 1)
    replay.add(concat_phases(phase), np.arange(len(limits), dtype=np.float32)[:, None])
    return replay


def test_sampled_transitions_are_uniform_over_every_valid_transition():
    """Each stored transition is equally likely, whatever its sequence's length: a sequence is
    drawn in proportion to its valid transitions, and no padding slot is ever drawn."""
    replay = _filled_replay()
    lengths = replay.lengths[:replay.size]
    assert len(set(lengths.tolist())) > 1  # early terminations: unequal lengths
    win = replay.sample_transitions(60_000, np.random.default_rng(0))
    seq = win["task"][:, 0].long().numpy()  # task features 0, 1, 2 name the sequence
    share = np.bincount(seq, minlength=3) / len(seq)
    np.testing.assert_allclose(share, lengths / lengths.sum(), atol=0.01)
    stored = {(s, tuple(replay.obs[s, t])) for s in range(3) for t in range(lengths[s])}
    drawn = {(s, tuple(o)) for s, o in zip(seq[:2000], win["obs"][:2000, 0].numpy(),
                                           strict=True)}
    assert drawn <= stored


def test_transition_windows_bootstrap_as_their_whole_sequence_does():
    """The two-slot window of a drawn transition gives the same bootstrap state and not-done
    flag as bootstrap_inputs over its whole stored sequence, across episode ends, at an Ant-like
    termination and at the sequence's last slot, with and without finite_horizon."""
    replay = _filled_replay()
    n = replay.size
    whole = {k: torch.from_numpy(getattr(replay, k)[:n]) for k in replay.FIELDS}
    whole["lengths"] = torch.from_numpy(replay.lengths[:n])
    win = replay.sample_transitions(500, np.random.default_rng(1))
    seq = win["task"][:, 0].long()
    t = torch.tensor([int(np.flatnonzero((replay.obs[s] == o.numpy()).all(1))[0])
                      for s, o in zip(seq.tolist(), win["obs"][:, 0], strict=True)])
    assert (win["lengths"] == 1).any() and (win["lengths"] == 2).any()
    for across in (True, False):
        for finite in (True, False):
            b_all, d_all = bootstrap_inputs(whole, across, finite)
            b_win, d_win = bootstrap_inputs(win, across, finite)
            torch.testing.assert_close(b_win[:, 0], b_all[seq, t])
            torch.testing.assert_close(d_win[:, 0], d_all[seq, t])
