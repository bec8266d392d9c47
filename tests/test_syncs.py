"""The host-sync counter: every value read of a tensor counted once, at the package's line."""

import pytest
import torch

from kshot_paper import syncs


def test_each_kind_of_value_read_is_counted_once_and_the_methods_are_restored():
    t = torch.arange(4.0)
    before = {name: getattr(torch.Tensor, name) for name in syncs.SYNC_METHODS}
    with syncs.counting_syncs() as counts:
        t[0].item()
        float(t[1])
        int(t[2])
        bool(t[3] > 0)
        t.tolist()  # one read, however many items
        t.cpu().numpy()
        if (t > 5).any():
            raise AssertionError
        t.sum()  # no read
    by_method = {name: sum(n for (m, _), n in counts.items() if m == name)
                 for name in syncs.SYNC_METHODS}
    assert by_method == {"item": 1, "tolist": 1, "numpy": 1, "cpu": 1, "__bool__": 2,
                         "__float__": 1, "__int__": 1}
    assert all(site == "outside kshot_paper" for _, site in counts)  # a test is not the package
    assert {name: getattr(torch.Tensor, name) for name in syncs.SYNC_METHODS} == before


def test_a_declared_host_read_is_not_counted_and_a_tensor_off_the_host_is_refused():
    t = torch.arange(3.0)
    with syncs.counting_syncs() as counts:
        assert syncs.host_read(t).tolist() == [0.0, 1.0, 2.0]  # the numpy array's tolist
        assert syncs.host_read(t, "tolist") == [0.0, 1.0, 2.0]
        assert syncs.host_read(t[1], "item") == 1.0
    assert sum(counts.values()) == 0
    with pytest.raises(ValueError, match="not on the host"):
        syncs.host_read(torch.zeros(2, device="meta"))


def test_the_packed_transfer_gives_back_every_tensor_bit_for_bit():
    """to_device's one transfer (here to the CPU, unpinned: the packing and unpacking it does
    on the way to a GPU): every dtype, shape and value back, other values passed through."""
    g = torch.Generator().manual_seed(0)
    tensors = {"obs": torch.randn(3, 5, 2, generator=g),
               "mask": torch.rand(3, 5, generator=g) > 0.5, "lengths": torch.tensor([5, 2, 4]),
               "eps": torch.randn(4, 6, generator=g)[:, :3],
               "scalar": torch.tensor(1.5), "host": {"kept": 1}}
    out = syncs._packed_transfer(tensors, torch.device("cpu"), pin=False)
    assert out["host"] is tensors["host"]
    for k, v in tensors.items():
        if isinstance(v, torch.Tensor):
            assert out[k].dtype == v.dtype and out[k].shape == v.shape and torch.equal(out[k], v)
    assert syncs.to_device(tensors, torch.device("cpu")) is tensors


def test_a_training_iteration_is_counted_at_the_package_lines_that_read_values():
    counts = syncs.iteration_syncs("cheetah_dir", "smoke")
    sites = {site for _, site in counts}
    assert sum(counts.values()) > 0
    assert any(site.startswith("kshot_paper/trainer_state.py:") for site in sites)  # a flush
    assert "outside kshot_paper" not in sites
    assert "| syncs | call | where |" in syncs.report(counts)


#: sizes that set no sync of an iteration, cut to keep the test fast: the sampler reads no
#: device value whatever the horizon, the networks' widths and the evaluation do not enter it
FAST = {"horizon": 25, "hidden": (32, 32), "context_dim": 16, "embed_dim": 16,
        "n_eval_tasks": 1}
BUDGET = 30


@pytest.mark.parametrize("benchmark", ["cheetah_dir", "ant_dir"])
def test_a_long_iteration_reads_at_most_30_device_values(benchmark):
    """The budget of host syncs an iteration (docs/performance.md, "Host syncs per
    iteration"), at the long preset's 100 critic updates and 25 replay meta-updates: the
    sampler acts on the host, the logged losses are read once, the finiteness checks at a few
    flush points, the LSTM's lengths come from the host."""
    counts = syncs.iteration_syncs(benchmark, "long", **FAST)
    assert sum(counts.values()) <= BUDGET, syncs.report(counts)


def test_a_strong_iteration_reads_at_most_30_device_values_however_many_its_updates():
    """The strong preset's structure (transition batches re-encoded every 12th critic step,
    replay meta-updates) at 24 and at 48 critic updates: the same count, within the budget,
    so its 1,200 updates read no more."""
    totals = []
    for updates in (24, 48):
        counts = syncs.iteration_syncs("cheetah_dir", "strong", **FAST, critic_updates=updates,
                                       replay_meta_updates=updates // 12)
        assert sum(counts.values()) <= BUDGET, syncs.report(counts)
        totals.append(sum(counts.values()))
    assert totals[0] == totals[1]
