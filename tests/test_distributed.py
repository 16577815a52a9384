"""training.distributed: the environment torchrun sets is read, and one that cannot describe a job is refused."""

from __future__ import annotations

import pytest
from deepim_warp.training.distributed import init_distributed


def _env(monkeypatch, **values):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    for name, value in values.items():
        monkeypatch.setenv(name, value)


def test_no_torchrun_variables_is_one_process(monkeypatch):
    for env in ({}, {"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0"}):
        _env(monkeypatch, **env)
        ctx = init_distributed("cpu")
        assert (ctx.rank, ctx.world_size, ctx.initialized, ctx.is_main) == (0, 1, False, True)


@pytest.mark.parametrize("env, message", [
    # WORLD_SIZE=2 without RANK ran every process alone as rank 0: each wrote the same run folder
    ({"WORLD_SIZE": "2"}, r"RANK: WORLD_SIZE is 2 but RANK is not set"),
    # a rank past the world waited for the others forever (rank 0) or failed inside gloo ("rank < size. 2 vs 2")
    ({"WORLD_SIZE": "2", "RANK": "2"}, r"RANK: expected 0 \.\. 1 \(WORLD_SIZE 2\), got 2"),
    ({"WORLD_SIZE": "2", "RANK": "-1"}, r"RANK: expected 0 \.\. 1 \(WORLD_SIZE 2\), got -1"),
    ({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "-1"}, r"LOCAL_RANK: expected an integer >= 0, got -1"),
    ({"WORLD_SIZE": "0", "RANK": "0"}, r"WORLD_SIZE: expected an integer >= 1, got 0"),
])
def test_an_inconsistent_environment_is_named(monkeypatch, env, message):
    _env(monkeypatch, **env)
    with pytest.raises(ValueError, match=message):
        init_distributed("cpu")
