"""Copies between host and device without a host wait (deepim_warp.transfer): the values arrive unchanged."""

from __future__ import annotations

import torch

from deepim_warp.transfer import to_device, to_host_later


def test_cpu_tensors_pass_through_unchanged(gen):
    x = torch.rand(3, 4, generator=gen, dtype=torch.float64)
    host, ready = to_host_later(x)
    assert host is x and ready is None
    assert torch.equal(to_device(x, "cpu", torch.float32), x.float())


def test_cuda_round_trip_without_a_host_wait(cuda_device, cuda_sync_sites, gen):
    x = torch.rand(5, 7, generator=gen, dtype=torch.float64)
    with cuda_sync_sites() as found:
        dev = to_device(x, cuda_device)
        host, ready = to_host_later(dev * 2)
    assert found == []
    ready.synchronize()
    assert host.device.type == "cpu" and host.is_pinned()
    assert torch.equal(host, x * 2)
