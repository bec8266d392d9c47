"""The host-sync counter: every value read of a tensor counted once, at the package's line."""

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


def test_a_training_iteration_is_counted_at_the_package_lines_that_read_values():
    counts = syncs.iteration_syncs("cheetah_dir", "smoke")
    sites = {site for _, site in counts}
    assert sum(counts.values()) > 0
    assert any(site.startswith("kshot_paper/sampler.py:") for site in sites)
    assert "outside kshot_paper" not in sites
    assert "| syncs | call | where |" in syncs.report(counts)
