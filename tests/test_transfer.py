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


def test_the_event_marks_the_copy_on_the_tensors_own_device(gen):
    # x on cuda:1 while cuda:0 is current: the copy runs on cuda:1's stream, so the event must be recorded there
    # (recorded on cuda:0's it could report the copy done while cuda:1 still works on x).
    import pytest

    if torch.cuda.device_count() < 2:
        pytest.skip("needs two CUDA devices")
    x = torch.rand(2048, 2048, generator=gen).to("cuda:1")
    with torch.cuda.device(0):
        y = x
        for _ in range(20):  # queue enough work on cuda:1 that an early event would show
            y = y @ x / 2048
        host, ready = to_host_later(y)
        ready.synchronize()
        seen = host.clone()  # read before anything else waits for cuda:1
    assert torch.equal(seen, y.cpu())
